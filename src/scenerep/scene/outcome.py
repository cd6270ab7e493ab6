"""How an episode ends, and its reward (paper Section IV-B, Eq. 15): one module for all backends.

An episode ends when the ego reaches its target (success), collides, drives out of the
viable routes (off-road, or onto a lane from which the target cannot be reached any more),
runs out of time, or the simulator fails. The reward is sparse: +1 at the target, -1 for a
collision or leaving the viable routes, 0 otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import Enum

from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.world import Mission


class Outcome(str, Enum):
    """The end of an episode."""

    SUCCESS = "success"
    COLLISION = "collision"
    OFF_ROUTE = "off_route"
    TIMEOUT = "timeout"
    SIM_ERROR = "sim_error"

    @property
    def terminated(self) -> bool:
        """A true end of the MDP: the value after it is zero."""
        return self in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.OFF_ROUTE)

    @property
    def truncated(self) -> bool:
        """Cut short from outside the MDP: bootstrapping from the last state stays valid."""
        return self in (Outcome.TIMEOUT, Outcome.SIM_ERROR)


def reward(outcome: Outcome | None) -> float:
    """Eq. 15: r = r_target + r_penalty (+1 success, -1 collision or off-route, else 0)."""
    if outcome is Outcome.SUCCESS:
        return 1.0
    if outcome in (Outcome.COLLISION, Outcome.OFF_ROUTE):
        return -1.0
    return 0.0


class OutcomeJudge:
    """Decides, each step, whether the episode of one mission has ended and how."""

    def __init__(self, graph: LaneGraph, mission: Mission, max_steps: int) -> None:
        unknown = [i for i in mission.target_lanes if i not in graph.lanes]
        if not mission.target_lanes or unknown:
            raise ValueError(f"mission target lanes must be lanes of the graph, got {mission.target_lanes}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.mission = mission
        self.max_steps = max_steps
        self.target_lanes = frozenset(mission.target_lanes)
        self.viable_lanes: frozenset[str] = frozenset(graph.can_reach(set(mission.target_lanes)))
        """Lanes from which a target lane can be reached (lane changes allowed): the ego's
        allowed lanes for route search, and leaving them is off-route."""

    def judge(
        self, ego_lane: tuple[str, float] | None, collided: bool, off_road: bool, step: int
    ) -> Outcome | None:
        """The outcome after `step` steps (1 after the first), or None while the episode runs.

        Priority: collision > off-route > success > timeout. `ego_lane` None alone is not
        off-route (junction interiors may briefly match no lane); with `off_road` it is.
        """
        if collided:
            return Outcome.COLLISION
        if off_road or (ego_lane is not None and ego_lane[0] not in self.viable_lanes):
            return Outcome.OFF_ROUTE
        if ego_lane is not None and ego_lane[0] in self.target_lanes and ego_lane[1] >= self.mission.target_s:
            return Outcome.SUCCESS
        if step >= self.max_steps:
            return Outcome.TIMEOUT
        return None


#: The rate of each outcome, by the name it has in progress.csv and eval.json.
RATE_OUTCOMES = {"success_rate": Outcome.SUCCESS, "collision_rate": Outcome.COLLISION,
                 "stagnation_rate": Outcome.TIMEOUT, "off_route_rate": Outcome.OFF_ROUTE}


def outcome_rates(outcomes: Sequence[str]) -> dict[str, float]:
    """Share of each outcome among `outcomes` (0 for all when there are none). Training
    rates count every episode of the window; evaluation passes only the episodes without
    a simulator error."""
    n = max(len(outcomes), 1)
    return {name: sum(o == outcome.value for o in outcomes) / n for name, outcome in RATE_OUTCOMES.items()}
