"""`scenerep` command line: scenarios, evaluate, train, bench, demo (argparse only: each
subcommand turns its options into one call of the package)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, NoReturn

from scenerep.agents.sac import UPDATE_EVERY_MODES
from scenerep.backends import BACKENDS
from scenerep.cli.analyze import add_parser as add_analyze_parser
from scenerep.cli.options import (
    add_traffic_arguments,
    add_train_arguments,
    backend_kwargs_from_args,
    checked,
    configs_from_args,
    nonnegative_int,
    positive_float,
    positive_int,
    resume_conflicts,
)
from scenerep.cli.report import add_parser as add_report_parser
from scenerep.cli.sweep import add_parser as add_sweep_parser
from scenerep.config import Range
from scenerep.registry import LEARNED, check_agent, make_trainer
from scenerep.scenarios.catalog import SCENARIOS, SPLITS, get_scenario
from scenerep.training.checkpoint import CheckpointError
from scenerep.training.config import DEVICES, TrainConfig
from scenerep.training.run_folder import CHECKPOINTS


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors, `error: argument --steps: must be ...` (exit
    status 2), like every other error of the CLI; the usage is left to --help."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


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
    import torch

    from scenerep.evaluation import evaluate_rule_based, evaluate_run, format_table

    if args.threads > 0:  # one small forward pass per step: more threads only contend (measured)
        torch.set_num_threads(args.threads)
    out = Path(args.out) if args.out else None
    common = dict(split=args.split, episodes=args.episodes, seed=args.seed, out_dir=out, render=args.render,
                  overwrite=args.overwrite)
    if args.run is not None:
        if args.agent is not None:
            raise ValueError(f"--agent {args.agent} and --run {args.run} both name the agent to evaluate; give one "
                             "(--agent: a rule-based driver, --run: a trained run, whose agent it is)")
        if args.n_neighbours is not None:
            raise ValueError("--n-neighbours is for rule-based agents; a run's state sizes are its model's")
        summary = evaluate_run(Path(args.run), args.checkpoint, scenario=args.scenario, backend=args.backend,
                               backend_overrides=backend_kwargs_from_args(args), device=args.device,
                               frame_skip=args.frame_skip, **common)
    else:
        if args.agent is None:
            raise ValueError("give --agent NAME (rule-based) or --run RUN (a trained agent)")
        summary = evaluate_rule_based(args.agent, args.scenario or "left_turn", backend=args.backend or "highway",
                                      frame_skip=1 if args.frame_skip is None else args.frame_skip,
                                      backend_kwargs=backend_kwargs_from_args(args),
                                      n_neighbours=args.n_neighbours, **common)
    print(format_table(summary))
    if out is not None:
        print(f"wrote {out / 'eval.json'} and {out / 'episodes.csv'}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "env":
        from scenerep.bench.env import bench_env

        result = bench_env(args.scenario, args.backend, args.steps or 300, args.flow_scale, args.frame_skip or 1)
    elif args.what == "train":
        from scenerep.bench.train import bench_train

        scenarios = args.scenario or ["left_turn"]
        if len(scenarios) > 1:
            raise ValueError("bench train times one --scenario")
        result = bench_train(args.agent or ["scenerep", "mst"], scenarios[0], steps=args.steps or 1000,
                             warmup=args.warmup_steps, frame_skip=args.frame_skip or 3, batch_size=args.batch_size,
                             threads=args.threads, device=args.device, sb3=not args.no_sb3,
                             update_every=args.update_every, update_every_mode=args.update_every_mode,
                             compile=args.compile)
    else:
        from scenerep.agents.sac import SACConfig
        from scenerep.bench.baselines import bench_baselines
        from scenerep.bench.learner import bench_learner

        cfg = SACConfig(batch_size=args.batch_size, update_every=args.update_every,
                        update_every_mode=args.update_every_mode)
        result = bench_learner(config=cfg, threads=args.threads, device=args.device, compile=args.compile)
        if not args.scenerep_only:
            print()
            result = {"scenerep": result, "baselines": bench_baselines(threads=args.threads, device=args.device)}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from scenerep.evaluation import markdown_table
    from scenerep.runs import read_json

    paths = [Path(p) / "eval.json" if Path(p).is_dir() else Path(p) for p in args.paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise ValueError(f"no eval.json at: {', '.join(missing)}")
    if args.over_seeds:
        from scenerep.analysis.seeds import seed_table

        print(seed_table(paths))
        return 0
    print(markdown_table([read_json(p) for p in paths]))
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
                         give_up_after=args.give_up_after,
                         split=args.split, checkpoint=args.checkpoint, device=args.device, resume=args.resume)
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


def _resume_configs(args: argparse.Namespace, out: Path) -> tuple[TrainConfig, Any]:
    """The settings a run in `out` resumes with: its own, with `--steps` applied. An
    option that differs from them, or a run already trained to its steps, is an error."""
    from scenerep.runs import checkpoint_counters, saved_configs
    from scenerep.training.run_folder import check_run_folder

    train, agent_cfg = saved_configs(out)
    conflicts = resume_conflicts(args, train, agent_cfg)
    if conflicts:
        raise ValueError(f"--resume: {'; '.join(conflicts)}: the run in {out} keeps the settings it was started "
                         "with; leave these options out, or start a new run in another --out")
    check_run_folder(out, resume=True)
    done = int(checkpoint_counters(out).get("step", 0))
    if args.steps is not None:
        train.steps = args.steps  # a resumed run may be extended
    if done >= train.steps:
        trained = (f"{done} of {train.steps} steps" if args.steps is None else
                   f"{done} steps, not fewer than --steps {args.steps}")
        raise ValueError(f"{out} already trained {trained}; pass --steps N (> {done}) to train further")
    return train, agent_cfg


def cmd_train(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.resume:
        train, agent_cfg = _resume_configs(args, out)
    else:
        train, agent_cfg = configs_from_args(args)
    if train.agent == "dt":
        from scenerep.training.offline import train_offline

        return train_offline(train, agent_cfg, out, dataset=args.dataset, resume=args.resume)
    if args.dataset is not None:
        raise ValueError(f"--dataset is for agent 'dt' (offline); {train.agent!r} learns from the simulator")
    from scenerep.training.trainer import TrainingInterrupted

    try:
        c = make_trainer(train, agent_cfg, out, resume=args.resume).train()
    except TrainingInterrupted as exc:  # SIGINT / SIGTERM: `last` is written, say how to go on
        print(exc, file=sys.stderr)
        return exc.exit_code
    best = (f"best training success {c.best_success:.2f} at step {c.best_step}" if c.best_step >= 0 else
            "no best checkpoint yet (no 20-episode window of the policy's with a success)")
    print(f"trained {c.step} steps, {c.episodes} episodes in {c.wall_s / 60:.1f} min; {best}; run in {out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from scenerep.demo import demo

    return demo(Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="scenerep", description=__doc__)
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error (bad input, a refused file) instead of one line")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenarios", help="list the scenarios and backends")
    s.set_defaults(func=cmd_scenarios)

    e = sub.add_parser("evaluate", help="evaluate an agent on a scenario split")
    e.add_argument("--agent", type=_agent, help="a rule-based agent (random, rdm, careful)")
    e.add_argument("--run", help="a training run folder: evaluates its best checkpoint")
    e.add_argument("--checkpoint", default="best", choices=CHECKPOINTS)
    e.add_argument("--scenario", type=_scenario, help=f"one of: {', '.join(SCENARIOS)}")
    e.add_argument("--backend", choices=BACKENDS)
    e.add_argument("--split", default="test", choices=SPLITS)
    e.add_argument("--episodes", type=positive_int, default=50)
    e.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the agent's own randomness")
    e.add_argument("--frame-skip", type=positive_int, default=None,
                   help="simulation steps per decision (default: 1; a run's own, which it must match)")
    e.add_argument("--render", type=nonnegative_int, default=0, metavar="N", help="write N episode videos (MP4 where imageio-ffmpeg is installed, else GIF)")
    e.add_argument("--flow-scale", type=positive_float, default=None, help="multiply the scenario's traffic flows "
                   "(default: 1, or the run's)")
    add_traffic_arguments(e)
    e.add_argument("--n-neighbours", type=positive_int, default=None,
                   help="rule-based agents: observe this many nearest neighbours (default: rdm 5, "
                        "Table II; careful 12)")
    e.add_argument("--device", default="auto", choices=DEVICES)
    e.add_argument("--threads", type=nonnegative_int, default=1,
                   help="torch CPU threads (default 1: a policy's one-observation forward pass is fastest so on "
                        "two cores, and an MST step took ~30x longer at torch's default on a busy machine; 0: "
                        "torch's default)")
    e.add_argument("--out", help="folder for eval.json, episodes.csv, trajectories/, videos/ (one that holds "
                                 "an earlier evaluation needs --overwrite)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace the earlier evaluation in --out: its eval.json, episodes.csv, trajectories/ "
                        "and videos/ are removed first (nothing else in the folder)")
    e.set_defaults(func=cmd_evaluate)

    tb = sub.add_parser("table", help="Markdown table of evaluation results (eval.json files or their folders)")
    tb.add_argument("paths", nargs="+")
    tb.add_argument("--over-seeds", action="store_true",
                    help="one row per agent, scenario, split, checkpoint and differing setting: each rate's "
                         "mean ± std over the training seeds, and every seed's success rate")
    tb.set_defaults(func=cmd_table)

    b = sub.add_parser("bench", help="speed benchmarks (print ratios measured in one run)")
    b.add_argument("what", choices=("env", "learner", "train"),
                   help="env: env steps/s vs bare simulation; learner: ms per update vs an MLP SAC; train: "
                        "end-to-end training steps/s of --agent vs Stable-Baselines3 SAC and the env alone")
    b.add_argument("--scenario", type=_scenario, action="append",
                   help="scenario(s) for `bench env` (default: the paper's five), the scenario of `bench train` "
                        "(default: left_turn)")
    b.add_argument("--backend", default="highway", choices=BACKENDS)
    b.add_argument("--steps", type=positive_int, default=None,
                   help="steps per scenario for `bench env` (default 300); timed steps after warm-up for "
                        "`bench train` (default 1000)")
    b.add_argument("--flow-scale", type=positive_float, default=1.0,
                   help="`bench env`: multiply the traffic flows (more vehicles on the road)")
    b.add_argument("--frame-skip", type=positive_int, default=None,
                   help="simulation steps per env step (default: `bench env` 1, `bench train` 3 as the runs use)")
    b.add_argument("--agent", action="append", default=None, choices=[a for a in LEARNED if a != "dt"],
                   help="`bench train`: agent(s) to time (repeatable; default: scenerep and mst)")
    b.add_argument("--warmup-steps", type=nonnegative_int, default=500,
                   help="`bench train`: random-action steps before the timed steps (default 500)")
    b.add_argument("--batch-size", type=positive_int, default=32, help="`bench learner` (its scenerep row) and `bench train`: batch size of every learner")
    b.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                   help="`bench learner` and `bench train`: the learners' device")
    b.add_argument("--update-every", type=positive_int, default=1,
                   help="`bench learner` (its scenerep row) and `bench train`: the speed option K of "
                        "`train --update-every` (default 1: one update per step)")
    b.add_argument("--compile", action="store_true",
                   help="`bench learner` (its scenerep row) and `bench train`: time our agents with "
                        "`train --compile`'s compiled encoders (minutes of compilation first, not timed)")
    b.add_argument("--update-every-mode", default="batch", choices=UPDATE_EVERY_MODES,
                   help="with --update-every K > 1: one update on a K-times batch, or K updates")
    b.add_argument("--no-sb3", action="store_true", help="`bench train`: skip Stable-Baselines3 (not installed)")
    b.add_argument("--threads", type=nonnegative_int, default=1,
                   help="torch threads for `bench learner` (1, as the trainer uses by default; 0: torch's)")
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
    r.add_argument("--episode", type=nonnegative_int, default=0)
    r.add_argument("--agent", default="rdm", choices=("rdm", "careful"), help="who drives meanwhile")
    r.add_argument("--steps", type=positive_int, default=30, help="agent steps to run")
    r.add_argument("--every", type=positive_int, default=10, help="write a PNG every this many steps")
    r.add_argument("--frame-skip", type=positive_int, default=3)
    r.add_argument("--size", type=checked(int, Range(8)), default=None, help="pixels per side (default 80)")
    r.add_argument("--resolution", type=positive_float, default=None, help="metres per pixel (default 0.4)")
    r.add_argument("--frames", type=positive_int, default=None, help="stacked frames (default 3)")
    r.add_argument("--out", default="runs/render_state")
    r.set_defaults(func=cmd_render_state)

    c = sub.add_parser("collect", help="record successful episodes of a trained run (Decision Transformer data)")
    c.add_argument("--run", required=True, help="a training run folder (its --checkpoint drives)")
    c.add_argument("--checkpoint", default="best", choices=CHECKPOINTS,
                   help="which of the run's checkpoints drives (default best; last where the run's best "
                        "training window tested worse than its end)")
    c.add_argument("--episodes", type=positive_int, default=500, help="successful episodes to keep")
    c.add_argument("--max-attempts", type=positive_int, default=None,
                   help="give up after this many episodes (default 20x)")
    c.add_argument("--give-up-after", type=positive_int, default=None,
                   help="give up after this many episodes if none succeeded (default: never)")
    c.add_argument("--split", default="train", choices=SPLITS)
    c.add_argument("--device", default="auto", choices=DEVICES)
    c.add_argument("--out", required=True, help="dataset file (.npz)")
    c.add_argument("--resume", action="store_true", help="continue the unfinished collection in OUT.partial.npz")
    c.set_defaults(func=cmd_collect)

    pl = sub.add_parser("plot", help="training curves (success / collision / stagnation) of run folders, as PNG")
    pl.add_argument("runs", nargs="+", help="run folders (with progress.csv)")
    pl.add_argument("--metric", action="append", default=None,
                    help="progress.csv column (repeatable; default: success, collision, stagnation rates)")
    pl.add_argument("--smooth", type=positive_int, default=5, help="moving average over this many log rows")
    pl.add_argument("--label", action="append", default=None,
                    help="legend label of a run (repeat once per run, in order; default: agent, scenario, "
                         "seed and the settings that differ between the runs)")
    pl.add_argument("--out", required=True, help="PNG file")
    pl.set_defaults(func=cmd_plot)

    pg = sub.add_parser("progress", help="training progress of run folders per window of steps, as a markdown "
                                         "table (success / collision / stagnation %%, alpha, entropy)")
    pg.add_argument("runs", nargs="+", help="run folders (with progress.csv)")
    pg.add_argument("--window", type=positive_int, default=10_000, help="agent steps per row")
    pg.add_argument("--label", action="append", default=None, help="column label of a run (once per run, in order)")
    pg.set_defaults(func=cmd_progress)

    d = sub.add_parser("demo", help="short training + test evaluation + a rendered episode")
    d.add_argument("--out", default="runs/demo")
    d.set_defaults(func=cmd_demo)
    add_sweep_parser(sub)
    add_report_parser(sub)
    add_analyze_parser(sub)
    return p


def _one_line(exc: Exception) -> str:
    """An error as one line: an OSError as `FILE: reason`, others with newlines folded."""
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return " ".join(str(exc).split())


def main(argv: list[str] | None = None) -> int:
    """Run one command. Bad input (ValueError), a refused checkpoint (CheckpointError)
    and a file that cannot be read or written (OSError) are one line `error: ...` and
    exit status 2; any other exception is a bug and keeps its traceback (as do these
    with --debug). Bad options exit 2 from argparse, with the same one-line form."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, CheckpointError, OSError) as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
