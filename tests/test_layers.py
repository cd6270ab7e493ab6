"""The package's imports run one way, in the paper's data flow: a static import graph of
every `import` and `from ... import` in src/scenerep (module level and inside functions),
checked for cycles and for imports against the layer order."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

#: Lowest first; a module may import its own layer or any below it (never a cycle).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("scenerep.files", "scenerep.config"),
    ("scenerep.scenarios", "scenerep.scene"),
    ("scenerep.backends",),
    ("scenerep.envs",),
    ("scenerep.models", "scenerep.data"),
    ("scenerep.agents",),
    ("scenerep.training",),
    ("scenerep.registry",),
    ("scenerep.runs", "scenerep.collect", "scenerep.evaluation", "scenerep.demo", "scenerep.sweep", "scenerep.sb3"),
    ("scenerep.analysis", "scenerep.bench"),
    ("scenerep.cli",),
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, source: str | None = None) -> set[str]:
    """The scenerep modules `path` imports anywhere in it (relative imports resolved)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text() if source is None else source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in found if m == "scenerep" or m.startswith("scenerep.")}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    files = sorted((SRC / "scenerep").rglob("*.py"))
    modules = {module_name(f): f for f in files}
    # Keep only names that are modules (drop `from scenerep.x import SomeClass` leaves).
    return {name: {m for m in imports_of(f) if m in modules and m != name} for name, f in modules.items()}


def layer_of(module: str) -> int:
    for rank, layer in enumerate(LAYERS):
        if any(module == top or module.startswith(top + ".") for top in layer):
            return rank
    raise AssertionError(f"module {module} is in no layer of LAYERS: add it to one")


def test_every_module_has_a_layer(graph):
    for module in graph:
        if module != "scenerep":
            layer_of(module)


def test_imports_follow_the_layer_order(graph):
    wrong = [f"{src} (layer {layer_of(src)}) imports {dst} (layer {layer_of(dst)})"
             for src, dsts in graph.items() if src != "scenerep"
             for dst in sorted(dsts) if dst != "scenerep" and layer_of(dst) > layer_of(src)]
    assert not wrong, "imports against the layer order:\n" + "\n".join(wrong)


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the directed graph `edges` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(edges.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def test_no_import_cycles(graph):
    # The package's own __init__ (which registers the gym ids) is left out: every
    # `import scenerep.x` runs it first, so it is an edge from everything.
    edges = {m: {d for d in ds if d != "scenerep"} for m, ds in graph.items() if m != "scenerep"}
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("lower, upper", [("scenerep.scene", "scenerep.backends"),
                                          ("scenerep.agents", "scenerep.training"),
                                          ("scenerep.training", "scenerep.registry")])
def test_named_boundaries(graph, lower, upper):
    bad = [f"{m} imports {d}" for m, ds in graph.items() if m.startswith(lower)
           for d in ds if d == upper or d.startswith(upper + ".")]
    assert not bad, bad


def test_nothing_below_the_cli_imports_it(graph):
    bad = [f"{m} imports {d}" for m, ds in graph.items() if not m.startswith("scenerep.cli")
           for d in ds if d.startswith("scenerep.cli")]
    assert not bad, bad


def test_the_checker_sees_hidden_imports_and_cycles():
    """What the checks rely on: imports inside functions and relative imports are found,
    and a cycle is reported."""
    fake = SRC / "scenerep" / "agents" / "probe.py"
    source = "def f():\n    from scenerep.training.trainer import Trainer\n    from ..data import replay\n"
    assert {"scenerep.training.trainer", "scenerep.data.replay"} <= imports_of(fake, source)
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
