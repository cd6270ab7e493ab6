"""Glue between the CLI and the trainer: options from the config dataclasses, run folders,
the demo, and policies for evaluating a run."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import typing
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scenerep.training.config import AgentConfig
from scenerep.training.trainer import TrainConfig, Trainer, load_agent

#: TrainConfig fields set by hand-written options (or not exposed).
_MANUAL = {"state", "backend_kwargs"}


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each dataclass field (used as the option's help)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for prev, node in zip(body, body[1:]):
        if isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name):
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _add_dataclass_options(parser: argparse.ArgumentParser, cls: type, skip: set[str], title: str) -> None:
    group = parser.add_argument_group(title)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = f"{docs.get(f.name, '')} (default: {default})"
        hint = hints[f.name]
        if hint is bool:
            group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=help_)
        elif typing.get_origin(hint) is tuple:
            group.add_argument(flag, dest=f.name, type=int, nargs="+", default=None, help=help_)
        else:
            group.add_argument(flag, dest=f.name, type=hint, default=None, help=help_)


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """`scenerep train` options: every TrainConfig and AgentConfig field, plus a few more."""
    from scenerep.agents.registry import LEARNED
    from scenerep.scenarios.catalog import SCENARIOS

    parser.add_argument("--out", required=True, help="run folder (config.json, progress.csv, checkpoints/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--flow-scale", type=float, default=None, help="multiply the scenario's traffic flows")
    _add_dataclass_options(parser, TrainConfig, _MANUAL, "run")
    _add_dataclass_options(parser, AgentConfig, set(), "agent (paper Table II defaults)")
    for action in parser._actions:
        if action.dest == "agent":
            action.help = f"one of: {', '.join(LEARNED)} (default: scenerep)"
        if action.dest == "scenario":
            action.help = f"one of: {', '.join(SCENARIOS)} (default: left_turn)"


def configs_from_args(args: argparse.Namespace) -> tuple[TrainConfig, AgentConfig]:
    """Dataclasses from parsed options (options left unset keep the defaults)."""
    from scenerep.agents.registry import LEARNED
    from scenerep.scenarios.catalog import get_scenario

    def pick(cls: type, skip: set[str]) -> dict[str, Any]:
        return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
                if f.name not in skip and getattr(args, f.name, None) is not None}

    train_kw = pick(TrainConfig, _MANUAL)
    if args.flow_scale is not None:
        train_kw["backend_kwargs"] = {"flow_scale": args.flow_scale}
    train = TrainConfig(**train_kw)
    if train.agent not in LEARNED:
        raise ValueError(f"unknown learned agent {train.agent!r}; valid: {', '.join(LEARNED)}")
    get_scenario(train.scenario)
    return train, AgentConfig(**pick(AgentConfig, set()))


def train_from_args(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.resume:
        saved = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else None
        if saved is None:
            raise ValueError(f"--resume: {out} holds no run (no config.json)")
        train = TrainConfig(**saved["train"])
        if args.steps is not None:
            train.steps = args.steps  # a resumed run may be extended
        agent_cfg = AgentConfig.from_dict(saved["agent"])
    else:
        train, agent_cfg = configs_from_args(args)
    trainer = Trainer(train, agent_cfg, out, resume=args.resume)
    c = trainer.train()
    print(f"trained {c.step} steps, {c.episodes} episodes in {c.wall_s / 60:.1f} min; "
          f"best training success {max(c.best_success, 0):.2f} at step {c.best_step}; run in {out}")
    return 0


class RunPolicy:
    """A trained agent as an evaluation policy: the mean action (deterministic)."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        return self.agent.act(obs, deterministic=True)


def load_run_policy(run: Path, which: str, device: str) -> tuple[Callable, str, dict]:
    agent, config = load_agent(run, which, device)
    return (lambda env: RunPolicy(agent)), config["train"]["agent"], config


def demo(out: Path) -> int:
    """`make demo`: train scenerep briefly on left_turn, evaluate it on the test split,
    render an episode. A few minutes on two CPU cores."""
    from scenerep.evaluation import evaluate, format_table

    run = out / "run"
    train = TrainConfig(agent="scenerep", scenario="left_turn", steps=2000, seed=0, log_every=100,
                        checkpoint_every=5)
    agent_cfg = AgentConfig(warmup_steps=500)
    resume = (run / "checkpoints" / "last").exists()
    c = Trainer(train, agent_cfg, run, resume=resume).train()
    print(f"demo training: {c.step} steps, {c.episodes} episodes, {c.wall_s:.0f} s")
    make_policy, name, _ = load_run_policy(run, "last", "auto")
    summary = evaluate(make_policy, "left_turn", "test", episodes=5, seed=0, out_dir=out / "eval",
                       render=1, agent_name=name)
    print(format_table(summary))
    print(f"wrote {out / 'eval' / 'eval.json'}, a rendered episode in {out / 'eval' / 'videos'}, "
          f"training log in {run / 'progress.csv'}")
    print("A 2000-step demo shows the pipeline works; see the README for full 100k-step runs.")
    return 0
