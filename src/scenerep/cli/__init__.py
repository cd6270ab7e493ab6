"""`scenerep` command line: scenarios, evaluate, train, bench, demo (argparse only: each
subcommand turns its options into one call of the package)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from scenerep.backends import BACKENDS
from scenerep.cli.options import (
    add_traffic_arguments,
    add_train_arguments,
    backend_kwargs_from_args,
    configs_from_args,
)
from scenerep.registry import check_agent, make_trainer
from scenerep.scenarios.catalog import SCENARIOS, SPLITS, get_scenario


def _scenario(name: str) -> str:
    try:
        return get_scenario(name).name
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _agent(name: str) -> str:
    try:
        return check_agent(name)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_scenarios(args: argparse.Namespace) -> int:
    print(f"backends: {', '.join(BACKENDS)} (smarts needs the [smarts] extra)\n")
    print(f"{'name':<14}{'gym id':<26}{'max steps':>10}  description")
    for s in SCENARIOS.values():
        print(f"{s.name:<14}{s.gym_id:<26}{s.max_steps:>10}  {s.description}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from scenerep.evaluation import evaluate_rule_based, evaluate_run, format_table

    out = Path(args.out) if args.out else None
    common = dict(split=args.split, episodes=args.episodes, seed=args.seed, out_dir=out, render=args.render)
    if args.run is not None:
        if args.n_neighbours is not None:
            print("error: --n-neighbours is for rule-based agents; a run's state sizes are its model's",
                  file=sys.stderr)
            return 2
        summary = evaluate_run(Path(args.run), args.checkpoint, scenario=args.scenario, backend=args.backend,
                               backend_overrides=backend_kwargs_from_args(args), device=args.device, **common)
    else:
        if args.agent is None:
            print("error: give --agent NAME (rule-based) or --run RUN (a trained agent)", file=sys.stderr)
            return 2
        summary = evaluate_rule_based(args.agent, args.scenario or "left_turn", backend=args.backend or "highway",
                                      frame_skip=args.frame_skip, backend_kwargs=backend_kwargs_from_args(args),
                                      n_neighbours=args.n_neighbours, **common)
    print(format_table(summary))
    if out is not None:
        print(f"wrote {out / 'eval.json'} and {out / 'episodes.csv'}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "env":
        from scenerep.bench.env import bench_env

        result = bench_env(args.scenario, args.backend, args.steps, args.flow_scale, args.frame_skip)
    else:
        from scenerep.bench.baselines import bench_baselines
        from scenerep.bench.learner import bench_learner

        result = bench_learner(threads=args.threads)
        if not args.scenerep_only:
            print()
            result = {"scenerep": result, "baselines": bench_baselines(threads=args.threads)}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from scenerep.evaluation import markdown_table

    paths = [Path(p) / "eval.json" if Path(p).is_dir() else Path(p) for p in args.paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise ValueError(f"no eval.json at: {', '.join(missing)}")
    if args.over_seeds:
        from scenerep.analysis.seeds import seed_table

        print(seed_table(paths))
        return 0
    print(markdown_table([json.loads(p.read_text()) for p in paths]))
    return 0


def cmd_render_state(args: argparse.Namespace) -> int:
    """Write the raster frames the image agents (drq, ppo) observe, one PNG per step."""
    from scenerep.analysis.state_frames import write_state_frames
    from scenerep.scene.raster import RasterConfig

    raster = replace(RasterConfig(), **{k: v for k, v in (("size", args.size), ("resolution", args.resolution),
                                                           ("frames", args.frames)) if v is not None})
    out = Path(args.out)
    written = write_state_frames(out, raster, scenario=args.scenario, split=args.split, episode=args.episode,
                                 agent=args.agent, steps=args.steps, every=args.every, frame_skip=args.frame_skip)
    print(f"wrote {written} PNGs ({raster.frames} frames each, oldest left; {raster.size}x{raster.size} px at "
          f"{raster.resolution} m/px) to {out}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from scenerep.collect import collect_dataset

    ds = collect_dataset(Path(args.run), args.episodes, out=Path(args.out), max_attempts=args.max_attempts,
                         split=args.split, device=args.device, resume=args.resume)
    print(f"kept {len(ds)} successful episodes ({ds.num_steps} steps) in {args.out}; "
          f"attempted {ds.meta.get('episodes_attempted')}")
    return 0


def cmd_progress(args: argparse.Namespace) -> int:
    from scenerep.analysis.curves import window_table

    print(window_table([Path(r) for r in args.runs], args.window, args.label))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from scenerep.analysis.curves import RATES, plot_progress

    out = plot_progress([Path(r) for r in args.runs], Path(args.out), tuple(args.metric or RATES), args.smooth,
                        args.label)
    print(f"wrote {out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from scenerep.runs import saved_configs

    out = Path(args.out)
    if args.resume:
        train, agent_cfg = saved_configs(out)
        if args.steps is not None:
            train.steps = args.steps  # a resumed run may be extended
    else:
        train, agent_cfg = configs_from_args(args)
    if train.agent == "dt":
        from scenerep.training.offline import train_offline

        return train_offline(train, agent_cfg, out, dataset=args.dataset, resume=args.resume)
    if args.dataset is not None:
        raise ValueError(f"--dataset is for agent 'dt' (offline); {train.agent!r} learns from the simulator")
    c = make_trainer(train, agent_cfg, out, resume=args.resume).train()
    print(f"trained {c.step} steps, {c.episodes} episodes in {c.wall_s / 60:.1f} min; "
          f"best training success {max(c.best_success, 0):.2f} at step {c.best_step}; run in {out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from scenerep.demo import demo

    return demo(Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scenerep", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenarios", help="list the scenarios and backends")
    s.set_defaults(func=cmd_scenarios)

    e = sub.add_parser("evaluate", help="evaluate an agent on a scenario split")
    e.add_argument("--agent", type=_agent, help="a rule-based agent (rdm, careful)")
    e.add_argument("--run", help="a training run folder: evaluates its best checkpoint")
    e.add_argument("--checkpoint", default="best", choices=("best", "last"))
    e.add_argument("--scenario", type=_scenario, help=f"one of: {', '.join(SCENARIOS)}")
    e.add_argument("--backend", choices=BACKENDS)
    e.add_argument("--split", default="test", choices=SPLITS)
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, default=0, help="seed of the agent's own randomness")
    e.add_argument("--frame-skip", type=int, default=1, help="simulation steps per decision")
    e.add_argument("--render", type=int, default=0, metavar="N", help="write N episode videos (GIF)")
    e.add_argument("--flow-scale", type=float, default=None, help="multiply the scenario's traffic flows "
                   "(default: 1, or the run's)")
    add_traffic_arguments(e)
    e.add_argument("--n-neighbours", type=int, default=None,
                   help="rule-based agents: observe this many nearest neighbours (default: rdm 5, "
                        "Table II; careful 12)")
    e.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    e.add_argument("--out", help="folder for eval.json, episodes.csv, trajectories/, videos/")
    e.set_defaults(func=cmd_evaluate)

    tb = sub.add_parser("table", help="Markdown table of evaluation results (eval.json files or their folders)")
    tb.add_argument("paths", nargs="+")
    tb.add_argument("--over-seeds", action="store_true",
                    help="one row per agent, scenario, split, checkpoint and differing setting: each rate's "
                         "mean ± std over the training seeds, and every seed's success rate")
    tb.set_defaults(func=cmd_table)

    b = sub.add_parser("bench", help="speed benchmarks (print ratios measured in one run)")
    b.add_argument("what", choices=("env", "learner"))
    b.add_argument("--scenario", type=_scenario, action="append",
                   help="scenario(s) for `bench env` (default: the paper's five)")
    b.add_argument("--backend", default="highway", choices=BACKENDS)
    b.add_argument("--steps", type=int, default=300, help="steps per scenario for `bench env`")
    b.add_argument("--flow-scale", type=float, default=1.0,
                   help="`bench env`: multiply the traffic flows (more vehicles on the road)")
    b.add_argument("--frame-skip", type=int, default=1,
                   help="`bench env`: simulation steps per env step (the training runs use 3)")
    b.add_argument("--threads", type=int, default=1,
                   help="torch threads for `bench learner` (1, as the trainer uses by default)")
    b.add_argument("--scenerep-only", action="store_true",
                   help="`bench learner`: skip the per-baseline rows (SAC-LSTM, DrQ, PPO, DT; about 2 min)")
    b.add_argument("--json", help="also write the numbers to this JSON file")
    b.set_defaults(func=cmd_bench)

    t = sub.add_parser("train", help="train a learned agent (Algorithm 1)")
    add_train_arguments(t)
    t.set_defaults(func=cmd_train)
    r = sub.add_parser("render-state", help="write the raster frames image agents see, as PNGs")
    r.add_argument("--scenario", type=_scenario, default="left_turn")
    r.add_argument("--split", default="test", choices=SPLITS)
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--agent", default="rdm", choices=("rdm", "careful"), help="who drives meanwhile")
    r.add_argument("--steps", type=int, default=30, help="agent steps to run")
    r.add_argument("--every", type=int, default=10, help="write a PNG every this many steps")
    r.add_argument("--frame-skip", type=int, default=3)
    r.add_argument("--size", type=int, default=None, help="pixels per side (default 80)")
    r.add_argument("--resolution", type=float, default=None, help="metres per pixel (default 0.4)")
    r.add_argument("--frames", type=int, default=None, help="stacked frames (default 3)")
    r.add_argument("--out", default="runs/render_state")
    r.set_defaults(func=cmd_render_state)

    c = sub.add_parser("collect", help="record successful episodes of a trained run (Decision Transformer data)")
    c.add_argument("--run", required=True, help="a training run folder (its best checkpoint drives)")
    c.add_argument("--episodes", type=int, default=500, help="successful episodes to keep")
    c.add_argument("--max-attempts", type=int, default=None, help="give up after this many episodes (default 20x)")
    c.add_argument("--split", default="train", choices=SPLITS)
    c.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    c.add_argument("--out", required=True, help="dataset file (.npz)")
    c.add_argument("--resume", action="store_true", help="continue the unfinished collection in OUT.partial.npz")
    c.set_defaults(func=cmd_collect)

    pl = sub.add_parser("plot", help="training curves (success / collision / stagnation) of run folders, as PNG")
    pl.add_argument("runs", nargs="+", help="run folders (with progress.csv)")
    pl.add_argument("--metric", action="append", default=None,
                    help="progress.csv column (repeatable; default: success, collision, stagnation rates)")
    pl.add_argument("--smooth", type=int, default=5, help="moving average over this many log rows")
    pl.add_argument("--label", action="append", default=None,
                    help="legend label of a run (repeat once per run, in order; default: agent, scenario, "
                         "seed and the settings that differ between the runs)")
    pl.add_argument("--out", required=True, help="PNG file")
    pl.set_defaults(func=cmd_plot)

    pg = sub.add_parser("progress", help="training progress of run folders per window of steps, as a markdown "
                                         "table (success / collision / stagnation %%, alpha, entropy)")
    pg.add_argument("runs", nargs="+", help="run folders (with progress.csv)")
    pg.add_argument("--window", type=int, default=10_000, help="agent steps per row")
    pg.add_argument("--label", action="append", default=None, help="column label of a run (once per run, in order)")
    pg.set_defaults(func=cmd_progress)

    d = sub.add_parser("demo", help="short training + test evaluation + a rendered episode")
    d.add_argument("--out", default="runs/demo")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
