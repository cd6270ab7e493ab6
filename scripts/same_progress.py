"""Compare two runs' progress.csv in every column but the timings: a refactor that must not
change behaviour (same seeds, same settings) gives identical learning curves and losses.

    python scripts/same_progress.py RUN_A RUN_B [RUN_A2 RUN_B2 ...]

Exits 1 and names the first differing row and column if any pair differs.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

TIMING = {"steps_per_s", "wall_s"}


def rows(run: Path) -> tuple[list[str], list[list[str]]]:
    with open(run / "progress.csv", newline="") as f:
        data = list(csv.reader(f))
    return data[0], data[1:]


def compare(a: Path, b: Path) -> str | None:
    """None if equal outside the timing columns, else what differs."""
    head_a, rows_a = rows(a)
    head_b, rows_b = rows(b)
    if head_a != head_b:
        return f"columns differ: {head_a} vs {head_b}"
    if len(rows_a) != len(rows_b):
        return f"{len(rows_a)} rows vs {len(rows_b)}"
    keep = [i for i, name in enumerate(head_a) if name not in TIMING]
    for n, (ra, rb) in enumerate(zip(rows_a, rows_b)):
        for i in keep:
            if ra[i] != rb[i]:
                return f"row {n + 1} column {head_a[i]}: {ra[i]} vs {rb[i]}"
    return None


def main(argv: list[str]) -> int:
    if len(argv) < 2 or len(argv) % 2:
        print(__doc__, file=sys.stderr)
        return 2
    failed = 0
    for a, b in zip(argv[::2], argv[1::2]):
        diff = compare(Path(a), Path(b))
        n = len(rows(Path(a))[1])
        print(f"{a} vs {b}: " + ("identical" if diff is None else f"DIFFER: {diff}") + f" ({n} rows)")
        failed += diff is not None
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
