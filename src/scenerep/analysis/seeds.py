"""Evaluation results grouped over training seeds (the paper reports each method over seeds).

Each eval.json of a trained agent says which run it came from (`run`: the training seed,
the checkpoint and the run's settings). Older eval.json files lack that block; for them
the run folder above the evaluation folder (RUN/eval_.../eval.json) supplies the seed and
settings, and the checkpoint is unknown. Evaluations are grouped by agent, scenario,
split, checkpoint and the settings that differ between the evaluations given (the seed
aside); a group then holds one evaluation per seed.
"""

from __future__ import annotations

import json
import re
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from scenerep.analysis.curves import differing_settings
from scenerep.runs import flat_settings, run_settings
from scenerep.training.run_folder import kept_weights

RATES = ("success_rate", "collision_rate", "stagnation_rate")


@dataclass(frozen=True)
class SeedResult:
    """One evaluation of one trained seed (or of a rule-based agent: seed None)."""

    path: Path
    summary: dict
    seed: int | None
    checkpoint: str | None  # best / last; None when the eval.json does not say
    settings: dict[str, object]


def _with_defaults(settings: dict[str, object]) -> dict[str, object]:
    """`settings` with the options its config predates filled in at today's defaults (a new
    option's default keeps the earlier behaviour), so an older run and a newer one with
    that option left at its default are one variant."""
    if "agent" not in settings:
        return settings
    from dataclasses import MISSING, fields

    from scenerep.registry import config_class
    from scenerep.training.config import TrainConfig

    try:
        agent_cls = config_class(str(settings["agent"]))
    except ValueError:
        return settings
    defaults = {section: {f.name: f.default for f in fields(cls) if f.default is not MISSING}
                for section, cls in (("train", TrainConfig), ("agent", agent_cls))}
    return {**flat_settings(defaults), **settings}


def read_seed_result(path: Path) -> SeedResult:
    """An eval.json (or its folder) with the training seed, checkpoint and settings it came from."""
    path = Path(path)
    file = path / "eval.json" if path.is_dir() else path
    if not file.exists():
        raise ValueError(f"no eval.json at {path}")
    summary = json.loads(file.read_text())
    run = summary.get("run")
    if run is not None:
        return SeedResult(file, summary, run.get("seed"), recorded_checkpoint(run, file, summary["split"]),
                          _with_defaults(dict(run.get("settings") or {})))
    settings = run_settings(file.parent.parent)  # RUN/eval_dir/eval.json, written before eval.json named its run
    return SeedResult(file, summary, settings.get("seed") if settings else None, None, _with_defaults(settings))


def _mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample std (None for a single value)."""
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else None


def _pct(mean: float, std: float | None) -> str:
    return f"{100 * mean:.0f}" if std is None else f"{100 * mean:.0f} ± {100 * std:.0f}"


def group_over_seeds(results: list[SeedResult]) -> list[tuple[dict[str, object], list[SeedResult]]]:
    """Groups of evaluations that differ only in the training seed, each sorted by seed.

    A group's key names agent, scenario, split, checkpoint and every setting whose value
    differs between the evaluations given (a setting an older config lacks is not counted).
    Two evaluations of one seed in one group are an error: they would count twice.
    """
    differing = differing_settings([r.settings for r in results])  # rule-based agents have none
    groups: dict[tuple, list[SeedResult]] = {}
    keys: dict[tuple, dict[str, object]] = {}
    for r in results:
        s = r.summary
        key = {"agent": s["agent"], "scenario": s["scenario"], "split": s["split"],
               "checkpoint": r.checkpoint or "-", **{k: r.settings.get(k, "-") for k in differing}}
        k = tuple(repr(v) for v in key.values())
        keys[k] = key
        group = groups.setdefault(k, [])
        twin = next((g for g in group if g.seed == r.seed), None)
        if twin is not None:
            raise ValueError(
                f"two evaluations of seed {r.seed} in one group: {twin.path} and {r.path} "
                f"({'checkpoint unknown: eval.json files from before it was recorded' if r.checkpoint is None else 'the same checkpoint'}); "
                "give one evaluation per seed (e.g. only the best checkpoints), or re-evaluate the runs"
            )
        group.append(r)
    return [(keys[k], sorted(g, key=lambda r: (r.seed is None, r.seed or 0))) for k, g in groups.items()]


def seed_table(paths: list[Path]) -> str:
    """A Markdown table: per group, the seeds, and each rate's mean ± std over them
    (sample std; none for one seed), with every seed's success rate."""
    if not paths:
        raise ValueError("no evaluations given")
    results = [read_seed_result(Path(p)) for p in paths]
    grouped = group_over_seeds(results)
    extra = [k for k in grouped[0][0] if k not in ("agent", "scenario", "split", "checkpoint")]
    head = ["agent", "scenario", "split", "checkpoint", *extra, "seeds", "episodes / seed",
            "success % (mean ± std)", "success % per seed", "collision %", "stagnation %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, group in grouped:
        rates = {name: _mean_std([g.summary[name] for g in group]) for name in RATES}
        episodes = sorted({g.summary["episodes"] for g in group})
        cells = [str(key[k]) for k in ("agent", "scenario", "split", "checkpoint", *extra)]
        cells += [
            ", ".join("-" if g.seed is None else str(g.seed) for g in group),
            "/".join(str(e) for e in episodes),
            _pct(*rates["success_rate"]),
            ", ".join(f"{100 * g.summary['success_rate']:.0f}" for g in group),
            _pct(*rates["collision_rate"]),
            _pct(*rates["stagnation_rate"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- For `scenerep report` (analysis.report): evaluations found in folders, named by method. ---

#: An evaluation folder as the README's commands and the sweep engine name it: eval_<split>_<checkpoint>.
_EVAL_FOLDER = re.compile(r"eval_(?P<split>[A-Za-z0-9]+)_(?P<checkpoint>best|last)")


def folder_checkpoint(file: Path, split: str) -> str | None:
    """The checkpoint an evaluation's folder name gives (RUN/eval_test_best/eval.json: best),
    when the name's split is the eval.json's own; None otherwise. For the eval.json files
    written before they recorded their checkpoint."""
    m = _EVAL_FOLDER.fullmatch(Path(file).parent.name)
    return m["checkpoint"] if m and m["split"] == split else None


def recorded_checkpoint(block: dict, file: Path, split: str) -> str | None:
    """The checkpoint an evaluation stands for, from eval.json's `run` block: the one it
    loaded, except that a request for `best` of a run that never had a best window is
    answered by its last policy (`run_folder.preference`), and that evaluation, in an
    eval_<split>_best folder, is the run's best checkpoint as well as its last."""
    loaded, folder = block.get("checkpoint") or {}, folder_checkpoint(file, split)
    which = loaded.get("which") or folder
    if which == "last" and folder == "best" and float(loaded.get("best_success", 0.0)) < 0:
        return "best"
    return which


def settings_with_defaults(settings: dict[str, object]) -> dict[str, object]:
    """A run's flat settings with the options its config predates at today's defaults
    (as `read_seed_result` fills them), so older and newer runs compare key by key."""
    return _with_defaults(dict(settings))


def evaluation_result(file: Path, summary: dict, run: Path | None) -> SeedResult:
    """One evaluation, already read, with its training seed, checkpoint and settings: from
    eval.json's `run` block, else from `run` (the run folder the caller found it under:
    RUN/eval_.../ or, in a sweep, TRIAL/run beside TRIAL/eval_.../) and the checkpoint its
    folder name gives. Without either it is a rule-based agent's (seed None, no settings)."""
    block = summary.get("run")
    if isinstance(block, dict):
        checkpoint = recorded_checkpoint(block, Path(file), summary["split"])
        return SeedResult(Path(file), summary, block.get("seed"), checkpoint,
                          _with_defaults(dict(block.get("settings") or {})))
    if run is None:
        return SeedResult(Path(file), summary, None, None, {})
    settings = run_settings(run)
    return SeedResult(Path(file), summary, settings.get("seed"), folder_checkpoint(file, summary["split"]),
                      _with_defaults(settings))


def _label_defaults(agent: str) -> dict[str, object]:
    """Today's default flat settings of a learned agent (its preset's defaults included);
    empty for a rule-based one."""
    from dataclasses import asdict

    from scenerep.registry import LEARNED, default_config
    from scenerep.training.config import TrainConfig

    if agent not in LEARNED:
        return {}
    return flat_settings({"train": asdict(TrainConfig()), "agent": asdict(default_config(agent))})


def variant_labels(agent: str, settings: list[dict[str, object]], defaults: dict[str, object] | None = None,
                   skip: tuple[str, ...] = ("backend",)) -> list[str]:
    """One method name per settings dict of one agent: the agent, plus each setting that
    differs between the dicts (`differing_settings`), or that the agent's preset sets
    (`PRESET_DEFAULTS`), and is not at its default, e.g. `scenerep (init_alpha 0.1)`. Two
    dicts that differ get two names (where they differ, at least one is off its default).
    `defaults` adds to today's (e.g. traffic keys: "default"); `skip` names settings shown
    elsewhere (the backend: one table each)."""
    from scenerep.registry import PRESET_DEFAULTS

    # A preset's own defaults name it: a run off one is labelled so even where all its runs
    # are (runs from before a preset's defaults changed keep telling what they trained).
    own = [k for k in PRESET_DEFAULTS.get(agent, {}) if k not in skip and any(k in s for s in settings)]
    differing = [k for k in differing_settings(settings) if k not in skip]
    differing += [k for k in own if k not in differing]
    base = {**_label_defaults(agent), **(defaults or {})}
    labels = []
    for s in settings:
        shown = [f"{k} {s[k]}" for k in differing if k in s and (k not in base or repr(s[k]) != repr(base[k]))]
        labels.append(f"{agent} ({', '.join(shown)})" if shown else agent)
    return labels


def _kept_weights(r: SeedResult) -> bool:
    """Whether the run folder of an evaluation (RUN/eval_*/eval.json, or a sweep's
    TRIAL/eval_*/eval.json beside TRIAL/run) holds its policy."""
    folder = Path(r.path).parent.parent
    return any(kept_weights(run) for run in (folder, folder / "run"))


def group_methods(results: list[SeedResult], method: Callable[[SeedResult], str]
                  ) -> tuple[list[tuple[dict[str, object], list[SeedResult]]], list[tuple[SeedResult, SeedResult]]]:
    """Evaluations grouped over seeds as `group_over_seeds` does, but keyed by method name
    (`method(r)`: the agent and the settings that tell its variants apart), backend,
    scenario, split and checkpoint; and a second evaluation of one seed in a group (the
    same run, checkpoint and split evaluated twice) is set aside, not an error. Returns the
    groups (each sorted by seed) and the (kept, dropped) pairs. Kept: the evaluation with
    more episodes; on a tie, one whose run folder kept its weights (so the cell can be
    re-evaluated); then the first by path."""
    groups: dict[tuple, dict[object, list[SeedResult]]] = {}
    keys: dict[tuple, dict[str, object]] = {}
    for r in sorted(results, key=lambda r: str(r.path)):
        s = r.summary
        key = {"method": method(r), "agent": s["agent"], "backend": s["backend"], "scenario": s["scenario"],
               "split": s["split"], "checkpoint": r.checkpoint or "-"}
        k = tuple(repr(v) for v in key.values())
        keys[k] = key
        groups.setdefault(k, {}).setdefault(r.seed, []).append(r)
    out: list[tuple[dict[str, object], list[SeedResult]]] = []
    duplicates: list[tuple[SeedResult, SeedResult]] = []
    for k, by_seed in groups.items():
        kept = []
        for candidates in by_seed.values():  # in path order: max() keeps the first of equals
            best = max(candidates, key=lambda r: (r.summary["episodes"], _kept_weights(r)))
            kept.append(best)
            duplicates += [(best, r) for r in candidates if r is not best]
        out.append((keys[k], sorted(kept, key=lambda r: (r.seed is None, r.seed or 0))))
    return out, duplicates
