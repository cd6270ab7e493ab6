"""The manual stays true to the code: every field of every settings dataclass has a
docstring (it is the field's --help text and its description on the configuration
reference page), the generated references have a row for every field and every command
option, and the doc pages the README, the sources and the scripts name exist. Needs no MkDocs: it imports the page generators
under docs/ (`make docs` builds the site itself, with --strict)."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import re
import sys
from pathlib import Path

import pytest

from scenerep.analysis.report import README_BEGIN, README_END
from scenerep.cli.options import field_docs
from scenerep.config import DictConfig

ROOT = Path(__file__).resolve().parent.parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


@pytest.fixture(scope="module")
def gen():
    return _load("gen_config_reference")


@pytest.fixture(scope="module")
def classes(gen):
    return gen.config_classes(sb3_optional=True)


def _dictconfig_subclasses_in_source() -> set[str]:
    """Names of the classes under src/scenerep that derive from DictConfig, read from the
    source (so a module the tests never import counts too)."""
    names = set()
    for path in (ROOT / "src" / "scenerep").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef):
                bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
                if "DictConfig" in bases:
                    names.add(node.name)
    return names


def test_the_reference_documents_every_settings_dataclass(classes):
    documented = {cls.__name__ for cls in classes}
    missing = _dictconfig_subclasses_in_source() - documented
    if importlib.util.find_spec("stable_baselines3") is None:
        missing.discard("SB3Config")
    assert not missing, f"settings classes not on the configuration reference (docs/gen_config_reference.py): {missing}"
    # the nested sections of TrainConfig (state, raster) are documented too
    assert {"TrainConfig", "StateConfig", "RasterConfig"} <= documented
    assert all(issubclass(c, DictConfig) or c.__name__ in ("StateConfig", "RasterConfig") for c in classes)


def test_every_config_field_has_a_docstring(classes):
    undocumented = {cls.__name__: sorted({f.name for f in dataclasses.fields(cls)} - set(field_docs(cls)))
                    for cls in classes}
    undocumented = {k: v for k, v in undocumented.items() if v}
    assert not undocumented, ("fields without a docstring (a string literal right under the field; it is the "
                              f"option's --help and its description in the manual): {undocumented}")
    for cls in classes:
        assert all(field_docs(cls)[f.name].strip() for f in dataclasses.fields(cls)), cls.__name__


def test_the_reference_has_a_row_for_every_field(gen, classes):
    page = gen.config_reference_markdown(sb3_optional=True)
    sections = dict(re.findall(r"^## (\w+)\n(.*?)(?=^## |\Z)", page, flags=re.S | re.M))
    assert set(sections) == {cls.__name__ for cls in classes}
    for cls in classes:
        rows = [line for line in sections[cls.__name__].splitlines() if line.startswith("| `")]
        assert [row.split("|")[1].strip() for row in rows] == [f"`{f.name}`" for f in dataclasses.fields(cls)]
        for row, f in zip(rows, dataclasses.fields(cls)):
            assert gen._cell(field_docs(cls)[f.name]) in row, (cls.__name__, f.name)


def test_the_reference_names_the_cli_flags_and_ranges(gen):
    page = gen.config_reference_markdown(sb3_optional=True)
    lr = next(line for line in page.splitlines() if line.startswith("| `lr` |"))  # SACConfig's, the first
    assert "`scenerep train --lr`" in lr and "&gt; 0" in lr and "`0.0001`" in lr  # "> 0", as an entity
    augment = next(line for line in page.splitlines() if line.startswith("| `augment` |"))
    assert "--no-augment" in augment and "drq `false`" in augment  # a preset's own default
    gamma = next(line for line in page.splitlines() if line.startswith("| `gamma` |"))
    assert "in [0, 1]" in gamma


def test_the_cli_reference_has_every_command_and_option():
    import argparse

    from scenerep.cli import build_parser

    page = _load("gen_cli_reference").cli_reference_markdown()
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        assert f"## scenerep {name}\n" in page
        for action in parser._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"<code>{flag}" in page or f" / {flag}" in page, (name, flag)


def test_the_results_page_is_the_readme_block():
    page = _load("gen_results_page").results_markdown((ROOT / "README.md").read_text())
    readme = (ROOT / "README.md").read_text()
    assert readme.count(README_BEGIN) == 1 and readme.count(README_END) == 1
    assert "| agent | left_turn |" in page  # Table III by agent
    assert "](results/" not in page  # links outside the manual would fail mkdocs --strict


def test_doc_pages_named_by_the_readme_sources_scripts_and_specs_exist():
    named = set(re.findall(r"\]\((docs/[\w/.-]+?\.(?:md|png))(?:#[\w-]+)?\)", (ROOT / "README.md").read_text()))
    for folder in ("src", "scripts", "experiments"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".sh", ".toml"):
                named |= set(re.findall(r"\bdocs/[\w/.-]+?\.md\b", path.read_text()))
    assert named, "expected the README to link into docs/"
    missing = sorted(p for p in named if not (ROOT / p).is_file())
    assert not missing, f"named but missing: {missing}"
