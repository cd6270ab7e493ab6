"""Options of the `scenerep` commands: one option per settings-dataclass field (its
docstring is the help, its `LIMITS` / `CHOICES` the values argparse accepts), the traffic
options, the checked number types of the hand-written options, and the dataclasses built
from parsed options."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import typing
from collections.abc import Callable
from functools import lru_cache
from typing import Any

from scenerep.backends.highway import JUNCTION_MODELS, arrival_model
from scenerep.backends.smarts import EGO_IGNORING
from scenerep.config import ONE_OR_MORE, POSITIVE, ZERO_OR_MORE, Range
from scenerep.registry import CONFIG_CLASSES, LEARNED, PRESET_DEFAULTS, config_class, default_config
from scenerep.scenarios.catalog import SCENARIOS, get_scenario, parse_drivers, with_drivers
from scenerep.training.config import TrainConfig

#: TrainConfig fields set by hand-written options (or not exposed).
_MANUAL = {"state", "backend_kwargs", "raster"}


def _expects(kind: type, limit: Range | None) -> str:
    """`an integer >= 1`, `a number in [0, 1]`: what an option takes, for its error."""
    what = "an integer" if kind is int else "a number"
    if limit is None:
        return what
    if str(limit) == "finite":
        return f"a finite {what.split()[1]}"
    return f"{what} {limit}"


def checked(kind: type, limit: Range | None = None) -> Callable[[str], Any]:
    """An argparse `type=` that parses `kind` (int or float) and checks `limit`: a bad
    value is a one-line error at parse time naming the valid range."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {_expects(kind, limit)}, got {text!r}") from None
        if limit is not None and not limit.contains(value):
            raise argparse.ArgumentTypeError(f"must be {_expects(kind, limit)}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


positive_int = checked(int, ONE_OR_MORE)
nonnegative_int = checked(int, ZERO_OR_MORE)
positive_float = checked(float, POSITIVE)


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


def _add_option(group, name: str, hint: Any, help_: str, cls: type) -> None:
    """`--name` for field `name` of settings class `cls`: its type, and the range
    (`cls.LIMITS`) or choices (`cls.CHOICES`) its `__post_init__` checks."""
    flag = "--" + name.replace("_", "-")
    limit = getattr(cls, "LIMITS", {}).get(name)
    choices = getattr(cls, "CHOICES", {}).get(name)
    if hint is bool:
        group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_)
    elif typing.get_origin(hint) is tuple:
        group.add_argument(flag, dest=name, type=checked(typing.get_args(hint)[0], limit), nargs="+",
                           default=None, help=help_)
    elif hint in (int, float):
        group.add_argument(flag, dest=name, type=checked(hint, limit), default=None, help=help_)
    else:
        group.add_argument(flag, dest=name, type=hint, choices=choices, default=None, help=help_)


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]


def _add_dataclass_options(parser: argparse.ArgumentParser, cls: type, skip: set[str], title: str) -> None:
    group = parser.add_argument_group(title)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in skip:
            _add_option(group, f.name, hints[f.name], f"{docs.get(f.name, '')} (default: {_default(f)})", cls)


def add_junctions_argument(parser: argparse.ArgumentParser) -> None:
    """`--junctions`: the highway backend's junction model (see `JunctionRoad`)."""
    parser.add_argument("--junctions", choices=JUNCTION_MODELS, default=None,
                        help="highway traffic's junction rule: route (default) or straight (the traffic "
                             "before commit c49fb41, to reproduce the runs made on it)")


def add_traffic_arguments(parser: argparse.ArgumentParser) -> None:
    """`--junctions`, `--arrivals`, `--ego-ignoring` and `--drivers`: the traffic settings beyond
    `--flow-scale`."""
    add_junctions_argument(parser)
    parser.add_argument("--arrivals", default=None, metavar="poisson|platoons[:CYCLE:GREEN]",
                        help="highway traffic's arrivals: poisson or platoons from coordinated "
                             "upstream signals (the scenario's cycle, or CYCLE s with GREEN fraction green); "
                             "default: the scenario's own (poisson in all five)")
    parser.add_argument("--ego-ignoring", choices=EGO_IGNORING, default=None,
                        help="SMARTS traffic's ignoring of the ego at junctions: step (SUMO's draw every "
                             "simulation step, the default) or pair (drawn once per car, as the highway "
                             "backend draws per pair of vehicles)")
    parser.add_argument("--drivers", action="append", metavar="FIELD=LOW,HIGH", default=None,
                        help="replace a range of the split's driver distribution (repeatable), e.g. "
                             "ignore_foe_prob=0.8,1.0 or sigma=0.2: for calibration sweeps")


def backend_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Backend settings given on the command line (only those given), checked before any
    simulator starts."""
    kw: dict[str, Any] = {}
    if getattr(args, "flow_scale", None) is not None:
        kw["flow_scale"] = args.flow_scale
    if getattr(args, "junctions", None) is not None:
        kw["junctions"] = args.junctions
    if getattr(args, "arrivals", None) is not None:
        arrival_model(args.arrivals)  # a clear error before any simulator starts
        kw["arrivals"] = args.arrivals
    if getattr(args, "ego_ignoring", None) is not None:
        kw["ego_ignoring"] = args.ego_ignoring
    if getattr(args, "drivers", None):
        kw["drivers"] = parse_drivers(args.drivers)
        scenario = get_scenario(getattr(args, "scenario", None) or "left_turn")
        try:  # the fields and ranges, as the backend will apply them
            with_drivers(scenario, getattr(args, "split", None) or "train", kw["drivers"])
        except ValueError as exc:
            raise ValueError(f"--drivers: {exc}") from None
    return kw


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """`scenerep train` options: every TrainConfig field and every field of the agents'
    configs (SACConfig, PPOConfig, DTConfig), plus a few more. A field several agents
    share (`--lr`, `--gamma`, ...) is one option applied to whichever agent is trained."""
    parser.add_argument("--out", required=True, help="run folder (config.json, progress.csv, checkpoints/)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint, with the settings in its "
                             "config.json (an option that differs from them is an error; --steps may extend it)")
    parser.add_argument("--flow-scale", type=positive_float, default=None,
                        help="multiply the scenario's traffic flows")
    add_traffic_arguments(parser)
    parser.add_argument("--dataset", default=None, help="dt: episode dataset from `scenerep collect`")
    _add_dataclass_options(parser, TrainConfig, _MANUAL, "run")
    seen: set[str] = set()
    classes = CONFIG_CLASSES
    short = {cls: who.split(":")[0] for cls, who in classes.items()}
    for cls, who in classes.items():
        group = parser.add_argument_group(f"{cls.__name__} ({who}; paper / original defaults)")
        docs, hints = field_docs(cls), typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in seen:
                continue
            seen.add(f.name)
            defaults = [f"{short[cls]} {_default(f)}"]
            for other in classes:  # the same option in another agent's config
                match = [g for g in dataclasses.fields(other) if g.name == f.name] if other is not cls else []
                if match:
                    defaults.append(f"{short[other]} {_default(match[0])}")
            defaults += [f"{agent} {d[f.name]}" for agent, d in PRESET_DEFAULTS.items()
                         if f.name in d and d[f.name] != f.default]  # not where it only names the default
            _add_option(group, f.name, hints[f.name], f"{docs.get(f.name, '')} (default: {'; '.join(defaults)})",
                        cls)
    for action in parser._actions:
        if action.dest == "agent":
            action.choices = LEARNED
            action.help = f"one of: {', '.join(LEARNED)} (default: scenerep)"
        if action.dest == "scenario":
            action.help = f"one of: {', '.join(SCENARIOS)} (default: left_turn)"
        if action.dest == "steps":
            action.help += "; with --resume, the run's new total (a finished run may be extended)"


def configs_from_args(args: argparse.Namespace) -> tuple[TrainConfig, Any]:
    """Dataclasses from parsed options (options left unset keep the agent's defaults).
    An option the chosen agent has no field for is an error, not silently ignored."""
    train_kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
                if f.name not in _MANUAL and getattr(args, f.name, None) is not None}
    backend_kw = backend_kwargs_from_args(args)
    if backend_kw:
        train_kw["backend_kwargs"] = backend_kw
    train = TrainConfig(**train_kw)
    if train.agent not in LEARNED:
        raise ValueError(f"unknown learned agent {train.agent!r}; valid: {', '.join(LEARNED)}")
    get_scenario(train.scenario)
    cls = config_class(train.agent)
    own = {f.name for f in dataclasses.fields(cls)}
    given = {f.name for c in CONFIG_CLASSES for f in dataclasses.fields(c)
             if getattr(args, f.name, None) is not None}
    foreign = sorted(given - own)
    if foreign:
        flags = ", ".join("--" + n.replace("_", "-") for n in foreign)
        raise ValueError(f"option(s) {flags} do not apply to agent {train.agent!r} ({cls.__name__})")
    return train, default_config(train.agent, **{n: getattr(args, n) for n in given})


def _given_value(value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def resume_conflicts(args: argparse.Namespace, train: TrainConfig, agent_cfg: Any) -> list[str]:
    """The options given with `--resume` that differ from the run's saved settings, as
    `--lr 0.001 (run: 0.0001)`. `--steps` is not one: a resumed run may be extended."""
    out: list[str] = []
    for f in dataclasses.fields(TrainConfig):
        given = getattr(args, f.name, None)
        if f.name in _MANUAL or f.name == "steps" or given is None:
            continue
        if given != getattr(train, f.name):
            out.append(f"--{f.name.replace('_', '-')} {_given_value(given)} (run: {getattr(train, f.name)})")
    saved_kw = train.backend_kwargs or {}
    for name, given in backend_kwargs_from_args(args).items():
        if given != saved_kw.get(name):
            flag = "--drivers" if name == "drivers" else "--" + name.replace("_", "-")
            shown = " ".join(args.drivers) if name == "drivers" else given
            out.append(f"{flag} {shown} (run: {saved_kw.get(name, 'unset')})")
    own = {f.name for f in dataclasses.fields(agent_cfg)}
    seen: set[str] = set()
    for cls in CONFIG_CLASSES:
        for f in dataclasses.fields(cls):
            given = getattr(args, f.name, None)
            if f.name in seen or given is None:
                continue
            seen.add(f.name)
            flag = "--" + f.name.replace("_", "-")
            if f.name not in own:
                out.append(f"{flag} {_given_value(given)} (not a setting of agent {train.agent!r})")
                continue
            saved = getattr(agent_cfg, f.name)
            if (tuple(given) if isinstance(saved, tuple) else given) != saved:
                out.append(f"{flag} {_given_value(given)} (run: {_given_value(saved)})")
    return out
