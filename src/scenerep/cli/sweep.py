"""`scenerep sweep SPEC --out DIR`: the options of the sweep command (argparse only)."""

from __future__ import annotations

import argparse
from pathlib import Path

from scenerep.cli.options import positive_int
from scenerep.sweep import export_trials, load_sweep, plan, run_sweep, select


def add_parser(sub) -> None:
    s = sub.add_parser("sweep", help="train and evaluate a grid of trials from a TOML spec (experiments/*.toml) "
                                     "on Ray Tune: this machine, or a cluster with --address")
    s.add_argument("spec", help="sweep spec (TOML), e.g. experiments/smoke.toml")
    s.add_argument("--out", required=True, help="sweep folder: trials/<trial>/run, eval_*/, DONE")
    s.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                   help="run only the trials with this id, agent, scenario, seed or variant (repeatable: every key given must "
                        "hold, and one of a key's values: `--only seed=0 --only seed=1` runs both seeds)")
    s.add_argument("--max-concurrent", type=positive_int, default=None, metavar="N",
                   help="at most N trials at once (default: as many as the CPUs allow, one CPU per trial unless "
                        "the spec's [resources] says otherwise)")
    s.add_argument("--address", default=None,
                   help="Ray cluster to join (`auto` after `ray start --head`); default: a local Ray on this machine")
    s.add_argument("--device", default=None, choices=("cpu", "cuda"),
                   help="train on this device; cuda asks Ray for the spec's gpus_per_trial (default 1) per trial")
    s.add_argument("--dry-run", action="store_true",
                   help="list the trials, their status and the expected CPU-hours, and run nothing")
    s.add_argument("--export", default=None, metavar="DIR",
                   help="run nothing: copy the finished trials' config.json, progress.csv, policy.pt and "
                        "evaluations (eval.json, episodes.csv) to DIR/<scenario>/<agent>[_<variant>]_<sweep>_s<seed> "
                        "(e.g. results/train, to commit them)")
    s.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    sweep = load_sweep(args.spec)
    trials = select(sweep.trials, args.only)
    if not trials:
        raise ValueError(f"no trial of {args.spec} matches --only {' '.join(args.only)}")
    out = Path(args.out)
    if args.export is not None:
        if args.dry_run:
            raise ValueError("--export and --dry-run: give one of them")
        rows = export_trials(sweep, out, trials, Path(args.export))
        for trial_id, folder, status in rows:
            print(f"[{trial_id}] {status}: {folder}")
        print(f"sweep {sweep.name}: {sum(s != 'not done' for _, _, s in rows)} of {len(rows)} trial(s) in {args.export}")
        return 0
    print(plan(out, sweep, trials), flush=True)
    if args.dry_run:
        return 0
    records = run_sweep(sweep, out, trials, address=args.address, max_concurrent=args.max_concurrent,
                        device=args.device)
    print(f"sweep {sweep.name}: {len(records)} trial(s) done in {out}")
    return 0
