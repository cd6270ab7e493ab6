"""`scenerep report DIR [DIR ...] --out REPORT`: the paper's result tables and figures
from run folders and evaluations (`scenerep.analysis.report`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from scenerep.cli.options import positive_int
from scenerep.scenarios.catalog import SPLITS
from scenerep.training.run_folder import CHECKPOINTS


def cmd_report(args: argparse.Namespace) -> int:
    """Write REPORT/report.md (+ CSVs, PNGs); print its path and what it counted."""
    from scenerep.analysis.report import build_report

    summary = build_report([Path(d) for d in args.dirs], Path(args.out), split=args.split,
                           checkpoint=args.checkpoint, reps=args.reps, plans=[Path(x) for x in args.plan or []])
    print(summary.path)
    print(f"{summary.cells} cells, {summary.runs} runs, {summary.skipped} skipped, "
          f"{summary.duplicates} duplicates set aside")
    if args.readme:
        from scenerep.analysis.report import readme_block, slt_readme_block, update_readme

        report_md = Path(summary.path).read_text()
        update_readme(Path(args.readme), readme_block(report_md, args.out, args.plan),
                      slt_readme_block(report_md, args.out))
        print(f"updated the generated tables in {args.readme}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """The `report` subcommand."""
    p = subparsers.add_parser(
        "report", help="the paper's result tables (III, IV, V) and figures from run folders and eval.json files",
        description="Reads every eval.json and run folder (config.json + progress.csv) under the folders given "
                    "and writes REPORT/report.md, a CSV per table and PNG figures.")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="folders to search (recursively)")
    p.add_argument("--out", required=True, metavar="REPORT", help="folder for report.md, the CSVs and PNGs")
    p.add_argument("--split", default="test", choices=SPLITS, help="the split of the tables (default: test)")
    p.add_argument("--checkpoint", default="best", choices=CHECKPOINTS,
                   help="the checkpoint of the main tables (default: best, the paper's protocol)")
    p.add_argument("--reps", type=positive_int, default=2000, help="bootstrap resamples per interval (default 2000)")
    p.add_argument("--plan", action="append", default=None, metavar="SPEC",
                   help="a sweep spec (TOML, repeatable): list its cells' seeds done, stopped early and missing, "
                        "and the CPU-hours the rest needs")
    p.add_argument("--readme", default=None, metavar="FILE",
                   help="also put the main Table III into FILE between its generated-block markers (README.md), and "
                        "the SLT question's tables and T_G figure where FILE has that block's markers")
    p.set_defaults(func=cmd_report)
    return p
