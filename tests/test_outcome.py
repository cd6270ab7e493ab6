"""Episode outcomes and the sparse reward of Eq. 15."""

from __future__ import annotations

import numpy as np
import pytest

from scenerep.scene.lane_graph import Lane, LaneGraph, polyline
from scenerep.scene.outcome import Outcome, OutcomeJudge, reward
from scenerep.scene.world import Mission


def make_lane(lane_id: str, points, successors=(), **kw) -> Lane:
    pts_P2, heading_P = polyline(np.asarray(points, dtype=float), 1.0)
    return Lane(lane_id, pts_P2, heading_P, tuple(successors), **kw)


def junction() -> LaneGraph:
    """Start s (2 lanes s0/s1) -> junction lanes j0 (straight) / j1 (left) -> t (target) / w (wrong way)."""
    return LaneGraph(
        {
            "s0": make_lane("s0", [[0, 0], [50, 0]], ["j0"], left="s1"),
            "s1": make_lane("s1", [[0, 3.2], [50, 3.2]], ["j1"], right="s0"),
            "j0": make_lane("j0", [[50, 0], [60, 0]], ["w"]),
            "j1": make_lane("j1", [[50, 3.2], [60, 13.2]], ["t"]),
            "t": make_lane("t", [[60, 13.2], [60, 60]]),
            "w": make_lane("w", [[60, 0], [100, 0]]),
        }
    )


MISSION = Mission(start_lanes=("s0", "s1"), target_lanes=("t",), target_s=30.0)


@pytest.fixture
def judge() -> OutcomeJudge:
    return OutcomeJudge(junction(), MISSION, max_steps=100)


def test_viable_lanes_are_those_reaching_the_target(judge):
    assert judge.viable_lanes == {"s0", "s1", "j1", "t"}  # s0 reaches t by changing lane


def test_running_episode_has_no_outcome(judge):
    assert judge.judge(("s0", 10.0), collided=False, off_road=False, step=5) is None
    assert judge.judge(("t", 29.9), collided=False, off_road=False, step=99) is None


def test_each_outcome_is_detected(judge):
    assert judge.judge(("s1", 10.0), True, False, 5) is Outcome.COLLISION
    assert judge.judge(("s1", 10.0), False, True, 5) is Outcome.OFF_ROUTE
    assert judge.judge(("j0", 3.0), False, False, 5) is Outcome.OFF_ROUTE  # wrong way: target lost
    assert judge.judge(("w", 3.0), False, False, 5) is Outcome.OFF_ROUTE
    assert judge.judge(("t", 30.0), False, False, 5) is Outcome.SUCCESS
    assert judge.judge(("s0", 10.0), False, False, 100) is Outcome.TIMEOUT


def test_no_lane_is_off_route_only_when_off_road(judge):
    assert judge.judge(None, collided=False, off_road=False, step=5) is None
    assert judge.judge(None, collided=False, off_road=True, step=5) is Outcome.OFF_ROUTE


def test_priority_collision_offroute_success_timeout(judge):
    assert judge.judge(("t", 40.0), collided=True, off_road=True, step=100) is Outcome.COLLISION
    assert judge.judge(("t", 40.0), collided=False, off_road=True, step=100) is Outcome.OFF_ROUTE
    assert judge.judge(("t", 40.0), collided=False, off_road=False, step=100) is Outcome.SUCCESS
    assert judge.judge(("w", 1.0), collided=False, off_road=False, step=100) is Outcome.OFF_ROUTE


def test_success_needs_target_lane_and_arclength():
    judge = OutcomeJudge(junction(), Mission(("s0",), ("t",), target_s=0.0), max_steps=10)
    assert judge.judge(("t", 0.0), False, False, 1) is Outcome.SUCCESS
    assert judge.judge(("j1", 12.0), False, False, 1) is None


def test_terminated_truncated_and_reward():
    assert {o for o in Outcome if o.terminated} == {Outcome.SUCCESS, Outcome.COLLISION, Outcome.OFF_ROUTE}
    assert {o for o in Outcome if o.truncated} == {Outcome.TIMEOUT, Outcome.SIM_ERROR}
    assert all(o.terminated != o.truncated for o in Outcome)
    assert Outcome("off_route") is Outcome.OFF_ROUTE and Outcome.SUCCESS == "success"
    assert reward(Outcome.SUCCESS) == 1.0
    assert reward(Outcome.COLLISION) == reward(Outcome.OFF_ROUTE) == -1.0
    assert reward(Outcome.TIMEOUT) == reward(Outcome.SIM_ERROR) == reward(None) == 0.0


def test_bad_mission_rejected():
    with pytest.raises(ValueError):
        OutcomeJudge(junction(), Mission(("s0",), ("nope",)), max_steps=10)
    with pytest.raises(ValueError):
        OutcomeJudge(junction(), MISSION, max_steps=0)
