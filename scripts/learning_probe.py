"""The slow learning test's procedure for one agent and seed, with settings changed:
trains on `overtake` (frame skip 3), then prints the deterministic success rate of the
last and of the best checkpoint on the test's 30 test episodes, as one JSON line.

    python scripts/learning_probe.py scenerep --seed 1 --set init_alpha=0.1
    python scripts/learning_probe.py ppo --steps 14000 --set entropy_coef=0.05

Defaults are `tests/test_learning.py`'s (read from it, so the two cannot drift apart);
`--set FIELD=VALUE` (repeatable) overrides one agent setting. The run folder (progress.csv,
checkpoints) is kept under --out.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import pathlib

import torch

from scenerep.agents.registry import IMAGE_AGENTS, default_config
from scenerep.evaluation import evaluate
from scenerep.scene.raster import RasterConfig
from scenerep.training.runs import RunPolicy
from scenerep.training.trainer import TrainConfig, Trainer, load_agent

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
    overrides = dict(t.BASELINE.get(args.agent, {**t.LEARNER, "buffer_size": steps}))
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            p.error(f"--set needs FIELD=VALUE, got {item!r}")
        overrides[field] = ast.literal_eval(value)
    tag = "_".join([args.agent, f"s{args.seed}", str(steps), *(s.replace("=", "") for s in args.set)])
    out = args.out / tag

    torch.manual_seed(args.seed)
    cfg = TrainConfig(agent=args.agent, scenario="overtake", steps=steps, seed=args.seed, log_every=500,
                      checkpoint_every=100, frame_skip=t.FRAME_SKIP)
    trainer = Trainer(cfg, default_config(args.agent, **overrides), out, progress=False)
    trainer.train()
    env_kwargs = {"frame_skip": t.FRAME_SKIP, "raster": RasterConfig() if args.agent in IMAGE_AGENTS else None}

    def success(agent) -> float:
        return evaluate(lambda env: RunPolicy(agent), "overtake", "test", t.EPISODES, progress=False,
                        env_kwargs=env_kwargs)["success_rate"]

    row = {"agent": args.agent, "seed": args.seed, "steps": steps, "set": args.set,
           "last": success(trainer.agent), "best": success(load_agent(out, "best", "cpu")[0]), "run": str(out)}
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
