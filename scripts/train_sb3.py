"""Train Stable-Baselines3's SAC with the MST extractor into a run folder of this project
(`scenerep.sb3.train_sb3`), so `scenerep evaluate --run OUT` and `scenerep report` read it
like a run of `scenerep train`. Needs the `[bench]` extra (stable-baselines3).

    python scripts/train_sb3.py --scenario left_turn --steps 100000 --frame-skip 3 --out runs/sb3_left_turn_s0
    scenerep evaluate --run runs/sb3_left_turn_s0 --out runs/sb3_left_turn_s0/eval_test_best
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scenerep.scenarios.catalog import SCENARIOS


def main(argv: list[str] | None = None) -> int:
    from scenerep.cli.options import add_traffic_arguments, backend_kwargs_from_args, positive_float
    from scenerep.sb3 import SB3Config, train_sb3

    d = SB3Config()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="left_turn", choices=tuple(SCENARIOS))
    p.add_argument("--steps", type=int, default=100_000, help="agent steps to train for (default: 100000)")
    p.add_argument("--seed", type=int, default=0, help="run seed: initialisation, exploration, episodes")
    p.add_argument("--frame-skip", type=int, default=1, help="simulation steps (0.1 s) per decision (default: 1)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"default: {d.batch_size}")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default: {d.lr:g})")
    p.add_argument("--buffer-size", type=int, default=d.buffer_size, help=f"replay capacity (default: {d.buffer_size})")
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps,
                   help=f"random actions before learning starts (default: {d.warmup_steps})")
    p.add_argument("--init-alpha", type=float, default=d.init_alpha,
                   help=f"initial entropy coefficient, auto-tuned from there (default: {d.init_alpha:g}; "
                        "our mst runs on left_turn used 0.1)")
    p.add_argument("--tau", type=float, default=d.tau, help=f"Polyak weight of the target critics (default: {d.tau:g})")
    p.add_argument("--width", type=int, default=d.width, help=f"MST width (default: {d.width})")
    p.add_argument("--heads", type=int, default=d.heads, help=f"MST attention heads (default: {d.heads})")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--flow-scale", type=positive_float, default=None, help="traffic flow multiplier (as train)")
    add_traffic_arguments(p)  # --junctions, --arrivals, --drivers: the traffic settings of `scenerep train`
    p.add_argument("--out", required=True, type=Path, help="the run folder to write (must hold no run)")
    args = p.parse_args(argv)
    try:
        settings = SB3Config(batch_size=args.batch_size, lr=args.lr, buffer_size=args.buffer_size,
                             warmup_steps=args.warmup_steps, width=args.width, heads=args.heads,
                             init_alpha=args.init_alpha, tau=args.tau)
        train_sb3(args.out, scenario=args.scenario, steps=args.steps, seed=args.seed, frame_skip=args.frame_skip,
                  settings=settings, device=args.device, backend_kwargs=backend_kwargs_from_args(args),
                  progress=True)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"run folder: {args.out} (evaluate: scenerep evaluate --run {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
