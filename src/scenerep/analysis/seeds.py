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
import statistics
from dataclasses import dataclass
from pathlib import Path

from scenerep.analysis.curves import differing_settings
from scenerep.runs import flat_settings, run_settings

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
        return SeedResult(file, summary, run.get("seed"), (run.get("checkpoint") or {}).get("which"),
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
