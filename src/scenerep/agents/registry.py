"""Agents by name: rule-based drivers and the learned presets, behind one `Policy` API."""

from __future__ import annotations

from scenerep.agents.rule_based import CAREFUL, RDM, GapAcceptanceDriver, RuleBasedDriver
from scenerep.agents.sac import PRESETS

RULE_BASED = {"rdm": RDM, "careful": CAREFUL}
#: Learned agents (trained with `scenerep train`, evaluated from a run folder).
LEARNED = tuple(PRESETS)
AGENTS = (*RULE_BASED, *LEARNED)


def check_agent(name: str) -> str:
    """Return `name` if it is a known agent, else raise an error listing the valid ones."""
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(AGENTS)}")
    return name


def make_rule_based(name: str, env) -> RuleBasedDriver:
    """A rule-based driver for `env` (it reads the env's lane graph and mission: its map)."""
    if name not in RULE_BASED:
        raise ValueError(
            f"agent {name!r} is not rule-based; rule-based agents: {', '.join(RULE_BASED)} "
            f"(learned agents are evaluated with `--run RUN`)"
        )
    inner = env.unwrapped
    cls = GapAcceptanceDriver if name == "careful" else RuleBasedDriver
    return cls(inner.backend.lane_graph, inner.backend.mission, RULE_BASED[name])
