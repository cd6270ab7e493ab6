"""What the manual's page generators (`docs/gen_*.py`) share: this checkout's `src/` first
on the import path, Markdown table cells, and writing a page (through mkdocs-gen-files
during `mkdocs build`, to stdout when a generator is run by hand)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "src"
if str(SRC) not in sys.path:  # document this checkout's code, whatever else is installed
    sys.path.insert(0, str(SRC))


def markdown_cell(text: str) -> str:
    """Text for a Markdown table cell: one line, `|` escaped, and outside code spans `<` /
    `>` as entities (`trials/<trial>` would otherwise be read as an HTML tag) and `*`
    escaped (not emphasis)."""
    parts = " ".join(str(text).split()).replace("|", "\\|").split("`")
    return "`".join(p if i % 2 else p.replace("<", "&lt;").replace(">", "&gt;").replace("*", "\\*")
                    for i, p in enumerate(parts))


def emit(module_name: str, page: str, markdown: Callable[[], str], edit_path: str) -> None:
    """A generator's entry point: under mkdocs-gen-files (`module_name` "<run_path>") write
    `page` with its edit link; run as a script, print the page."""
    if module_name == "<run_path>":
        import mkdocs_gen_files

        with mkdocs_gen_files.open(page, "w") as f:
            f.write(markdown())
        mkdocs_gen_files.set_edit_path(page, edit_path)
    elif module_name == "__main__":
        print(markdown())
