"""`scenerep analyze attention|trajectories|speed|pca`: the paper's analysis figures (the
attention figure, Fig. 9, 10, 11 and Table VI) from run folders and evaluations
(`scenerep.analysis`; how each is computed: docs/guide/analysis.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from scenerep.cli.options import nonnegative_int, positive_float, positive_int
from scenerep.scenarios.catalog import SCENARIOS, SPLITS, get_scenario
from scenerep.training.config import DEVICES
from scenerep.training.run_folder import CHECKPOINTS


def _scenario(name: str) -> str:
    try:
        return get_scenario(name).name
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _threads(args: argparse.Namespace) -> None:
    """One torch thread by default: single observations, where more threads only contend."""
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)


def _outcome(args: argparse.Namespace) -> str | None:
    return None if args.outcome == "all" else args.outcome


def _print_files(paths: list[Path]) -> None:
    for p in paths:
        print(f"wrote {p}")


def cmd_attention(args: argparse.Namespace) -> int:
    from scenerep.analysis.attention import analyze_attention, parse_steps

    _threads(args)
    window = (args.window, args.window * 2.0 / 3.0)
    res = analyze_attention(Path(args.run), args.scenario, args.episode, Path(args.out), steps=parse_steps(args.steps),
                            split=args.split, checkpoint=args.checkpoint, device=args.device, window_m=window,
                            px_per_m=args.px_per_m)
    print(f"episode {args.episode}: {res['decisions']} decisions, outcome {res['outcome']}")
    if res["skipped"]:
        print(f"skipped --steps beyond the episode: {', '.join(map(str, res['skipped']))}")
    _print_files([*res["stills"], res["video"], res["csv"]])
    return 0


def cmd_trajectories(args: argparse.Namespace) -> int:
    from scenerep.analysis.trajectories import plot_trajectories

    _print_files(plot_trajectories([Path(p) for p in args.inputs], args.scenario, Path(args.out), args.split,
                                   args.label, _outcome(args)))
    return 0


def cmd_speed(args: argparse.Namespace) -> int:
    from scenerep.analysis.speed import plot_speed

    _print_files(plot_speed([Path(p) for p in args.inputs], args.scenario, Path(args.out), args.split,
                            args.label, _outcome(args)))
    return 0


def cmd_pca(args: argparse.Namespace) -> int:
    from scenerep.analysis.pca import analyze_pca

    _threads(args)
    paths = analyze_pca([Path(r) for r in args.runs], args.scenario, args.episodes, Path(args.out), split=args.split,
                        checkpoint=args.checkpoint, actions=args.actions, seed=args.seed, extreme=args.extreme,
                        features=args.features, labels=args.label, device=args.device)
    print(Path(paths[2]).read_text().rstrip())
    _print_files(paths)
    return 0


def _common(p: argparse.ArgumentParser, scenario_required: bool = True) -> None:
    p.add_argument("--scenario", type=_scenario, required=scenario_required, help=f"one of: {', '.join(SCENARIOS)}")
    p.add_argument("--split", default="test", choices=SPLITS, help="the split of the episodes (default: test)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs, CSVs and Markdown tables")


def _model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default="best", choices=CHECKPOINTS)
    p.add_argument("--device", default="cpu", choices=DEVICES)
    p.add_argument("--threads", type=nonnegative_int, default=1, help="torch threads (default 1; 0: torch's own)")


def _evals(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="EVAL_OR_RUN",
                   help="evaluation folders (eval.json, episodes.csv, trajectories/) or run folders (their "
                        "eval_<split>_best, or their one eval_* of --scenario and --split)")
    p.add_argument("--label", action="append", default=None,
                   help="method name of an input (once per input, in order; default: its agent; inputs with one "
                        "name are pooled into one method)")
    p.add_argument("--outcome", default="success", choices=("success", "collision", "stagnation", "off_route", "all"),
                   help="episodes to show (default: the successful ones, as the paper)")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """The `analyze` subcommand and its four analyses."""
    p = subparsers.add_parser("analyze", help="the paper's analysis figures: attention, trajectories (Fig. 9), speed "
                                              "(Fig. 10), PCA and separability (Fig. 11, Table VI)",
                              description=__doc__)
    sub = p.add_subparsers(dest="analysis", required=True)

    a = sub.add_parser("attention", help="the MST's attention per level drawn on one episode (video and stills)")
    a.add_argument("--run", required=True, help="a training run of an MST agent")
    a.add_argument("--episode", type=nonnegative_int, default=0, help="episode index of the split (default 0)")
    a.add_argument("--steps", default=None, metavar="T,T,...",
                   help="decisions to write as stills (default: 4 spread over the episode)")
    a.add_argument("--window", type=positive_float, default=60.0, metavar="M",
                   help="width of each panel's window around the ego, metres (height 2/3 of it; default 60)")
    a.add_argument("--px-per-m", type=positive_float, default=8.0, help="pixels per metre (default 8)")
    _common(a, scenario_required=False)
    _model(a)
    a.set_defaults(func=cmd_attention)

    t = sub.add_parser("trajectories", help="successful test trajectories over the map, one panel per method (Fig. 9)")
    _evals(t)
    _common(t)
    t.set_defaults(func=cmd_trajectories)

    s = sub.add_parser("speed", help="speed profiles over time and distance, median and 25-75 %% band (Fig. 10)")
    _evals(s)
    _common(s)
    s.set_defaults(func=cmd_speed)

    c = sub.add_parser("pca", help="PCA of the critics' inputs coloured by Q, and the separability table "
                                   "(Fig. 11, Table VI); SAC-family runs")
    c.add_argument("runs", nargs="+", metavar="RUN", help="training runs of SAC-family agents")
    c.add_argument("--episodes", type=positive_int, default=10, help="test episodes whose states are used (default 10)")
    c.add_argument("--actions", type=positive_int, default=8,
                   help="actions per state from the policy, and as many uniform ones (default 8)")
    c.add_argument("--extreme", type=positive_float, default=5.0,
                   help="the extreme Q groups lie beyond this percentile from either end (default 5)")
    c.add_argument("--features", default="latent-action", choices=("latent-action", "critic-input"),
                   help="a point's vector: [h, a] (default) or [h, mean ReLU action embedding of the two Q heads]")
    c.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the sampled actions")
    c.add_argument("--label", action="append", default=None, help="method name of a run (once per run, in order)")
    _common(c)
    _model(c)
    c.set_defaults(func=cmd_pca)
    return p
