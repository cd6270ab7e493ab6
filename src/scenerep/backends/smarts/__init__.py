"""SMARTS backend. This module stays light (no simulator import): the CLI reads it."""

from __future__ import annotations

#: How SMARTS traffic ignores the ego at junctions: SUMO's draw every step, or once per car
#: (`scenarios` module doc).
EGO_IGNORING = ("step", "pair")
#: The ego's agent id, which SMARTS also gives the ego's twin in SUMO.
EGO = "ego"
