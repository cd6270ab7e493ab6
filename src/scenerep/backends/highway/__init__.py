"""highway-env backend. This module stays light (no simulator import): the CLI reads it."""

from __future__ import annotations

JUNCTION_MODELS = ("route", "straight")
"""How the traffic's junction rule predicts each car's future: along its route (the
default), or as a straight line with no fork rule (the traffic before commit c49fb41, kept
to reproduce the runs made on it)."""


def junction_model(name: str) -> str:
    """`name` if it is a junction model, else an error naming the valid ones."""
    if name not in JUNCTION_MODELS:
        raise ValueError(f"unknown junction model {name!r}; valid: {', '.join(JUNCTION_MODELS)}")
    return name
