"""The slow learning test's procedure for one agent and seed, with settings changed:
trains on `overtake` (frame skip 3), then prints the deterministic success rate of the
last and of the best checkpoint on the test's 30 test episodes, as one JSON line.

    python scripts/learning_probe.py scenerep --seed 1 --set init_alpha=0.1
    python scripts/learning_probe.py ppo --steps 14000 --set entropy_coef=0.05

Training and evaluation are `tests/test_learning.py`'s own functions, with its settings;
`--set FIELD=VALUE` (repeatable) overrides one agent setting. The run folder (progress.csv,
checkpoints) is kept under --out.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import pathlib

from scenerep.runs import load_agent

TESTS = pathlib.Path(__file__).resolve().parents[1] / "tests" / "test_learning.py"


def _test_module():
    spec = importlib.util.spec_from_file_location("test_learning", TESTS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    t = _test_module()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("agent")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="default: the test's for this agent")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/learning_probe"))
    args = p.parse_args()

    steps = args.steps or t.STEPS_OF.get(args.agent, t.STEPS)
    overrides = {}
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            p.error(f"--set needs FIELD=VALUE, got {item!r}")
        overrides[field] = ast.literal_eval(value)
    out = args.out / "_".join([args.agent, f"s{args.seed}", str(steps), *(s.replace("=", "") for s in args.set)])

    trainer = t.train_on_overtake(out, args.agent, args.seed, steps, overrides)
    row = {"agent": args.agent, "seed": args.seed, "steps": steps, "set": args.set,
           "last": t.overtake_success(trainer.agent, args.agent),
           "best": t.overtake_success(load_agent(out, "best", "cpu")[0], args.agent), "run": str(out)}
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
