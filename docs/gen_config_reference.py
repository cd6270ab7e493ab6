"""The configuration reference page (reference/config.md), generated from the settings
dataclasses at build time (mkdocs-gen-files runs this script), so it cannot drift from the
code or the CLI: every field's name, type, default, valid values (the class's `LIMITS` /
`CHOICES`, else the choices its CLI option accepts), its `scenerep` flag and its attribute
docstring, read by the same extractor that writes the CLI's --help texts
(`scenerep.cli.options.field_docs`).

    python docs/gen_config_reference.py     # the page's Markdown on stdout, without MkDocs

`tests/test_docs.py` imports `config_classes` and `config_reference_markdown` from here.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import sys
import types
import typing
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # gen_pages, beside this file
from gen_pages import ROOT, emit, markdown_cell as _cell  # (importing it puts src/ on the path)

PAGE = "reference/config.md"


@dataclasses.dataclass(frozen=True)
class Section:
    """One settings dataclass on the page, with where a user meets it."""

    cls: type
    where: str
    """Where its values live (config.json section, sweep-spec table, gym keyword)."""
    commands: tuple[tuple[str, argparse.ArgumentParser], ...]
    """(command label, its parser): a field is a flag of each parser that has an option
    whose destination is the field's name."""


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _sb3_script_parser() -> argparse.ArgumentParser:
    """The parser of scripts/train_sb3.py, captured by running its main() on --help."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_train_sb3_script", ROOT / "scripts" / "train_sb3.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    captured: list[argparse.ArgumentParser] = []
    original = argparse.ArgumentParser.parse_args

    def grab(self, args=None, namespace=None):
        captured.append(self)
        raise SystemExit(0)

    argparse.ArgumentParser.parse_args = grab  # type: ignore[method-assign]
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            module.main([])
    finally:
        argparse.ArgumentParser.parse_args = original  # type: ignore[method-assign]
    return captured[0]


def sections(sb3_optional: bool = False) -> list[Section]:
    """Every settings dataclass, in the page's order. `SB3Config` needs Stable-Baselines3
    (the [bench] extra, which make install installs): without it the page is not built,
    unless `sb3_optional` (the tests) leaves that class out."""
    from scenerep.agents.dt import DTConfig
    from scenerep.agents.ppo import PPOConfig
    from scenerep.agents.sac import SACConfig
    from scenerep.cli import build_parser
    from scenerep.scene.raster import RasterConfig
    from scenerep.scene.spaces import StateConfig
    from scenerep.training.config import TrainConfig

    sub = _subparsers(build_parser())
    train = (("scenerep train", sub["train"]),)
    out = [
        Section(TrainConfig, "`train` in a run's config.json; `[train]` in a sweep spec", train),
        Section(SACConfig, "`agent` in config.json; `[settings]` in a sweep spec", train),
        Section(PPOConfig, "`agent` in config.json; `[settings]` in a sweep spec", train),
        Section(DTConfig, "`agent` in config.json", train),
        Section(StateConfig, "`TrainConfig.state`, `env.state` in config.json; keyword arguments of the gymnasium "
                             "envs (`gym.make(\"scenerep/LeftTurn-v0\", n_neighbours=8)`)",
                (("scenerep evaluate", sub["evaluate"]),)),
        Section(RasterConfig, "`TrainConfig.raster`, `env.raster` in config.json (the image agents drq and ppo)",
                (("scenerep render-state", sub["render-state"]),)),
    ]
    try:
        from scenerep.sb3 import SB3Config
    except ImportError as exc:
        if sb3_optional:
            return out
        raise SystemExit(f"the configuration reference documents SB3Config: install the [bench] extra ({exc})")
    out.append(Section(SB3Config, "`agent` in the config.json of a `scripts/train_sb3.py` run",
                       (("scripts/train_sb3.py", _sb3_script_parser()),)))
    return out


def config_classes(sb3_optional: bool = False) -> list[type]:
    """The settings dataclasses the page documents."""
    return [s.cls for s in sections(sb3_optional)]


# ---------------------------------------------------------------------- formatting
def _type(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is tuple:
        return f"list of {typing.get_args(hint)[0].__name__}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type(h) for h in typing.get_args(hint))
    return getattr(hint, "__name__", str(hint))


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc]


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions if a.option_strings}


def field_rows(section: Section) -> list[dict[str, str]]:
    """One row per dataclass field: name, type, default, valid values, flags, description."""
    from scenerep.cli.options import field_docs
    from scenerep.registry import PRESET_DEFAULTS, SACConfig

    cls = section.cls
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    limits = getattr(cls, "LIMITS", {})
    choices = getattr(cls, "CHOICES", {})
    options = [(label, _options(parser)) for label, parser in section.commands]
    rows = []
    for f in dataclasses.fields(cls):
        default = f"`{_value(_default(f))}`"
        if cls is SACConfig:
            presets = [f"{agent} `{_value(d[f.name])}`" for agent, d in PRESET_DEFAULTS.items() if f.name in d]
            if presets:
                default += " (" + ", ".join(presets) + ")"
        flags = []
        valid = ""
        for label, opts in options:
            action = opts.get(f.name)
            if action is not None:
                flags.append(f"`{label} {' / '.join(action.option_strings)}`")
                if action.choices and not valid:
                    valid = "one of " + ", ".join(f"`{c}`" for c in action.choices)
        if f.name in limits:
            valid = str(limits[f.name])
            valid = "any finite number" if valid == "finite" else valid
            if typing.get_origin(hints[f.name]) is tuple:
                valid = "each " + valid
        elif f.name in choices:
            valid = "one of " + ", ".join(f"`{c}`" for c in choices[f.name])
        rows.append({"field": f"`{f.name}`", "type": _type(hints[f.name]), "default": default,
                     "valid": valid or "–", "flag": "<br>".join(flags) or "–",
                     "description": docs.get(f.name, "")})
    return rows


_COLUMNS = (("field", "field"), ("type", "type"), ("default", "default"), ("valid", "valid values"),
            ("flag", "command-line flag"), ("description", "description"))


def _class_doc(cls: type) -> str:
    return " ".join((cls.__doc__ or "").split())


def _backend_options() -> list[str]:
    """The `TrainConfig.backend_kwargs` flags of `scenerep train`, with their help."""
    from scenerep.cli import build_parser

    opts = _options(_subparsers(build_parser())["train"])
    lines = ["", "`backend_kwargs` is set by the traffic flags of `scenerep train` (and `scenerep evaluate`):", ""]
    for dest in ("flow_scale", "junctions", "arrivals", "drivers"):
        action = opts[dest]
        lines.append(f"- `{' / '.join(action.option_strings)}`: {_cell(action.help or '')}")
    return lines


def config_reference_markdown(sb3_optional: bool = False) -> str:
    """The whole page."""
    from scenerep.registry import CONFIG_CLASSES

    lines = [
        "# Configuration reference",
        "",
        "<!-- generated by docs/gen_config_reference.py from the settings dataclasses; do not edit -->",
        "",
        "Every setting of a run is a field of one of these dataclasses. This page is generated from the "
        "code when the manual is built: the defaults, the valid values (checked when a settings object is "
        "built, from Python, a config file or the command line) and the descriptions (each field's "
        "docstring, which is also its `--help` text) are the code's own.",
        "",
        "A run's `config.json` holds `train` (a `TrainConfig`), `agent` (the agent's config: `SACConfig`, "
        "`PPOConfig`, `DTConfig`, or `SB3Config` for a Stable-Baselines3 run) and `env` (frame skip, state "
        "sizes, raster and backend settings). A sweep spec's `[train]` table takes `TrainConfig` fields and "
        "`[settings]` the agent configs' fields ([Sweeps](../guide/sweeps.md)). `scenerep train --help` "
        "lists the same options with every agent's default.",
        "",
    ]
    for section in sections(sb3_optional):
        cls = section.cls
        lines += [f"## {cls.__name__}", "", f"`{cls.__module__}.{cls.__name__}`: {_class_doc(cls)}", "",
                  f"Where: {section.where}."]
        if cls in CONFIG_CLASSES:
            lines += ["", f"Agents: {CONFIG_CLASSES[cls]}."]
        lines += ["", "| " + " | ".join(title for _, title in _COLUMNS) + " |",
                  "|" + "---|" * len(_COLUMNS)]
        for row in field_rows(section):
            lines.append("| " + " | ".join(_cell(row[key]) for key, _ in _COLUMNS) + " |")
        if cls.__name__ == "TrainConfig":
            lines += _backend_options()
        lines.append("")
    return "\n".join(lines)


emit(__name__, PAGE, config_reference_markdown, "gen_config_reference.py")
