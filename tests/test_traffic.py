"""The highway backend's traffic: who yields to whom at junctions, how cars arrive, the safeguards."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road

from scenerep.backends.highway.traffic import NEIGHBOUR_MARGIN, TrafficVehicle, _on_lane_box
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.scenarios.catalog import get_scenario, parse_drivers, with_drivers


@pytest.fixture
def roundabout():
    """roundabout_b with no generated traffic: the test places every car itself."""
    env = ScenarioEnv("roundabout_b", backend_kwargs={"flow_scale": 0.0})
    env.reset(seed=1)
    backend = env.backend
    # Park the ego far from the west arm, where the cars below meet.
    backend.road.vehicles = [backend.ego]
    yield backend
    env.close()


def _car(backend, lane_index, s, speed, route_roads):
    net = backend.layout.network
    lane = net.get_lane(lane_index)
    v = TrafficVehicle(backend.road, lane.position(s, 0.0), lane.heading_at(s), speed,
                       target_lane_index=lane_index, enable_lane_change=False)
    v.lane_index, v.lane = lane_index, lane
    v.route = [lane_index] + [(a, b, None) for a, b in zip(route_roads[:-1], route_roads[1:])]
    backend.road.vehicles.append(v)
    return v


def test_paths_that_meet_at_the_merge_are_a_conflict(roundabout):
    """The positive control: a ring car and a car already moving through the entry arc
    meet where the arc joins the ring; by SUMO's rule the ring car yields to the car that
    is already in the junction."""
    net = roundabout.layout.network
    ring = ("x_west", "e_west", 0)
    entry = ("f_west", "e_west", 0)
    ring_car = _car(roundabout, ring, net.get_lane(ring).length - 12.0, 8.0, ["e_west", "x_south"])
    entry_car = _car(roundabout, entry, net.get_lane(entry).length - 10.0, 7.0, ["e_west", "x_south"])
    roundabout.road.enforce_road_rules()
    assert ring_car.is_yielding and not entry_car.is_yielding


EXIT_AND_INCOMING = [(s_exit, s_in) for s_exit in (2.0, 6.0, 10.0) for s_in in (10.0, 15.0, 20.0)]


@pytest.mark.parametrize("s_exit,s_in", EXIT_AND_INCOMING)
def test_a_car_taking_an_exit_and_a_car_coming_in_on_that_arm_do_not_conflict(roundabout, s_exit, s_in):
    """An exit arc and the arm's incoming lane run side by side; a straight-line guess off
    the curving exit crosses the incoming lane and stopped one of the two cars."""
    exiting = _car(roundabout, ("x_west", "g_west", 0), s_exit, 8.0, ["g_west", "o_west"])
    incoming = _car(roundabout, ("i_west", "f_west", 0), s_in, 9.0, ["f_west", "e_west", "x_south"])
    roundabout.road.enforce_road_rules()
    assert not exiting.is_yielding and not incoming.is_yielding


def test_cars_forking_apart_at_an_exit_do_not_yield_to_each_other(roundabout):
    """At a fork (the exit and the ring going on) the paths separate: no conflict."""
    exiting = _car(roundabout, ("x_west", "g_west", 0), 0.5, 8.0, ["g_west", "o_west"])
    going_on = _car(roundabout, ("x_west", "e_west", 0), 0.3, 8.5, ["e_west", "x_south"])
    roundabout.road.enforce_road_rules()
    assert not exiting.is_yielding and not going_on.is_yielding


def test_the_straight_line_junction_model_keeps_the_earlier_traffic():
    """`junctions="straight"` reproduces the traffic the README's left-turn runs trained on
    (the exiting car stops for the arm's incoming car: the artefact the route model fixes)."""
    stopped = 0
    for s_exit, s_in in EXIT_AND_INCOMING:
        env = ScenarioEnv("roundabout_b", backend_kwargs={"flow_scale": 0.0, "junctions": "straight"})
        env.reset(seed=1)
        backend = env.backend
        backend.road.vehicles = [backend.ego]
        exiting = _car(backend, ("x_west", "g_west", 0), s_exit, 8.0, ["g_west", "o_west"])
        incoming = _car(backend, ("i_west", "f_west", 0), s_in, 9.0, ["f_west", "e_west", "x_south"])
        backend.road.enforce_road_rules()
        stopped += exiting.is_yielding or incoming.is_yielding
        env.close()
    assert stopped >= len(EXIT_AND_INCOMING) // 2


def test_an_unknown_junction_model_is_named_with_the_valid_ones():
    with pytest.raises(ValueError, match="unknown junction model 'curvy'; valid: route, straight"):
        ScenarioEnv("left_turn", backend_kwargs={"junctions": "curvy"})


def test_a_setting_the_backend_does_not_have_is_named_with_its_settings():
    with pytest.raises(ValueError, match="backend 'highway' has no setting 'lights'; its settings: flow_scale, junctions"):
        ScenarioEnv("left_turn", backend_kwargs={"lights": True})


def _ignore_probs(env: ScenarioEnv) -> list[float]:
    env.reset(seed=0)  # traffic has run its warm-up
    return [v.params.ignore_foe_prob for v in env.backend.road.vehicles
            if isinstance(v, TrafficVehicle) and v.params is not None]


def test_driver_overrides_reach_the_traffic_of_the_named_split_only():
    """`drivers` (the CLI's --drivers) replaces ranges of one split's driver distribution,
    for calibration sweeps; the catalog's scenario and the other split are untouched."""
    spec = get_scenario("left_turn")
    forced = _ignore_probs(ScenarioEnv("left_turn", backend_kwargs={"drivers": {"ignore_foe_prob": [1.0, 1.0]}}))
    default = _ignore_probs(ScenarioEnv("left_turn"))
    assert forced and all(p == 1.0 for p in forced)
    assert default and not all(p == 1.0 for p in default)
    new = with_drivers(spec, "train", {"ignore_foe_prob": (0.5, 1.0), "sigma": 0.0})
    assert new.splits["train"].drivers.ignore_foe_prob == (0.5, 1.0) and new.splits["train"].drivers.sigma == 0.0
    assert new.splits["train"].drivers.min_gap == spec.splits["train"].drivers.min_gap
    assert new.splits["test"] == spec.splits["test"]
    assert new.episode_seed("train", 3) == spec.episode_seed("train", 3)
    assert spec.splits["train"].drivers.ignore_foe_prob == (0.0, 1.0)


@pytest.mark.parametrize(("drivers", "message"), [
    ({"courage": (0.0, 1.0)}, "unknown driver setting 'courage'; valid: speed_factor, .*sigma"),
    ({"ignore_foe_prob": (0.9, 0.1)}, "takes a range \\(low, high\\) with low <= high"),
    ({"ignore_foe_prob": 1.0}, "takes a range"),
    ({"sigma": (0.1, 0.2)}, "'sigma' takes one number"),
])
def test_bad_driver_overrides_are_named(drivers, message):
    with pytest.raises(ValueError, match=message):
        ScenarioEnv("left_turn", backend_kwargs={"drivers": drivers})


def test_drivers_option_parses_ranges_and_numbers():
    assert parse_drivers(["ignore_foe_prob=0.8,1", "sigma=0.2"]) == {"ignore_foe_prob": [0.8, 1.0], "sigma": 0.2}
    with pytest.raises(ValueError, match="FIELD=LOW,HIGH"):
        parse_drivers(["ignore_foe_prob"])


def test_vehicle_ids_do_not_come_from_memory_addresses(monkeypatch):
    """Vehicle ids are the scene state's track keys: a car spawned into the memory of a car
    that left (the same Python `id()`) must not take over its id and history. Here every
    object "has" the same address; ids must still be unique and stable."""
    import scenerep.backends.highway.backend as backend_module

    env = ScenarioEnv("left_turn")
    env.reset(seed=0)
    before = env.backend.vehicles().ids.tolist()
    monkeypatch.setattr(backend_module, "id", lambda obj: 12345, raising=False)
    env.backend.step()
    cars = env.backend.road.vehicles
    cars.append(TrafficVehicle(env.backend.road, cars[1].position.copy(), cars[1].heading, 5.0))
    after = env.backend.vehicles().ids.tolist()
    assert len(set(after)) == len(after) and after[-1] not in before
    kept = [v for v in before if v in after]
    assert kept and after[: len(kept)] == kept  # the cars still there keep their ids


# --------------------------------------------------------------------------- arrivals
def _spawn_log(arrivals: str, steps: int, flow_scale: float = 0.3):
    """(whether the upstream signal was green, cars that entered) at each backend step."""
    env = ScenarioEnv("left_turn", backend_kwargs={"flow_scale": flow_scale, "arrivals": arrivals})
    env.reset(seed=3)
    backend = env.backend
    seen = {id(v) for v in backend.road.vehicles}
    log = []
    for _ in range(steps):
        green = backend.signal_green()
        backend.step()
        new = [v for v in backend.road.vehicles if id(v) not in seen]
        seen |= {id(v) for v in new}
        log.append((green, len(new)))
    env.close()
    return log


def test_platoons_enter_only_while_the_upstream_signal_is_green_and_keep_the_mean_flow():
    platoons = _spawn_log("platoons:20:0.5", 3000)
    assert sum(n for green, n in platoons if not green) == 0  # nothing enters on red
    assert sum(n for green, n in platoons if green) > 30
    # Red and green alternate: 10 s of each.
    phases = [green for green, _ in platoons]
    switches = sum(a != b for a, b in itertools.pairwise(phases))
    assert 25 <= switches <= 31  # 300 s of a 20 s cycle: two switches per cycle
    poisson = _spawn_log("poisson", 3000)
    n_platoons, n_poisson = sum(n for _, n in platoons), sum(n for _, n in poisson)
    assert all(green for green, _ in poisson)
    assert 0.7 < n_platoons / n_poisson < 1.4  # the same mean rate, in bursts


def test_poisson_arrivals_are_the_default_traffic():
    def positions(kwargs):
        env = ScenarioEnv("left_turn", backend_kwargs=kwargs)
        env.reset(seed=5)
        for _ in range(50):
            env.backend.step()
        out = [tuple(v.position) for v in env.backend.road.vehicles]
        env.close()
        return out

    assert positions({}) == positions({"arrivals": "poisson"})
    assert positions({}) != positions({"arrivals": "platoons"})


@pytest.mark.parametrize("arrivals,message", [
    ("lights", "unknown arrivals 'lights'; valid: poisson, platoons"),
    ("poisson:3", "unknown arrivals 'poisson:3'"),
    ("platoons:30", "write platoons:CYCLE_S:GREEN_FRACTION"),
    ("platoons:30:1.5", "green fraction in \\(0, 1\\]"),
])
def test_bad_arrivals_are_named_with_the_valid_forms(arrivals, message):
    with pytest.raises(ValueError, match=message):
        ScenarioEnv("left_turn", backend_kwargs={"arrivals": arrivals})


# --------------------------------------------------------------------------- safeguards
def test_a_car_stopped_overlapping_another_is_taken_out_and_a_lone_stopped_car_is_not(roundabout):
    ring = ("x_west", "e_west", 0)
    parked = []
    for s in (2.0, 3.5, 30.0):  # the first two overlap; the third stands alone
        car = _car(roundabout, ring if s < 20 else ("i_west", "f_west", 0), s, 0.0, ["e_west", "x_south"])
        car.cruise_speed = car.target_speed = 0.0  # they stay where they are
        parked.append(car)
    for _ in range(40):  # 4 s: not yet stuck long enough
        roundabout.step()
    assert all(car in roundabout.road.vehicles for car in parked)
    for _ in range(15):
        roundabout.step()
    left = [car for car in parked if car in roundabout.road.vehicles]
    assert len(left) == 2 and parked[2] in left  # one of the overlapping pair is gone
    assert roundabout.ego in roundabout.road.vehicles


def test_a_car_moving_over_behind_the_ego_sees_the_ego_centred_in_its_target_lane():
    """An uncooperative driver ignores an ego cutting in until the ego is centred in its
    lane; the lane it is moving into counts too, else it drives into the ego ahead there."""
    env = ScenarioEnv("left_turn", backend_kwargs={"flow_scale": 0.0})
    env.reset(seed=1)
    backend = env.backend
    net = backend.layout.network
    car = _car(backend, ("w_in", "jw", 0), 5.0, 8.0, ["jw", "je"])
    ego = backend.ego
    ego.position = net.get_lane(("w_in", "jw", 1)).position(20.0, 0.0)  # centred in the next lane
    assert not car._ego_centred_ahead(ego)  # not in this car's lane, and it is not moving over
    car.target_lane_index = ("w_in", "jw", 1)  # now it moves over behind the ego
    assert car._ego_centred_ahead(ego)
    ego.position = net.get_lane(("w_in", "jw", 1)).position(20.0, 1.6)  # half out of that lane
    assert not car._ego_centred_ahead(ego)
    env.close()


def test_a_scenario_names_its_own_arrivals_and_the_option_overrides_them():
    from dataclasses import replace

    from scenerep.backends import make_backend
    from scenerep.scenarios.catalog import Platoons

    spec = replace(get_scenario("double_merge"), arrivals="platoons", platoons=Platoons(40.0, 0.75))
    assert make_backend("highway", spec, "train").signal == (40.0, 0.75)
    assert make_backend("highway", spec, "train", arrivals="poisson").signal is None
    assert make_backend("highway", spec, "train", arrivals="platoons:20:0.5").signal == (20.0, 0.5)


@pytest.mark.parametrize("scenario", ["left_turn", "roundabout_a"])
def test_the_act_phase_neighbour_search_finds_highway_envs_leaders_and_followers(scenario, monkeypatch):
    """`JunctionRoad.neighbour_vehicles` (each lane's cars found once per act phase, among
    those in the lane's box) answers as highway-env's scan of every car does, for every
    car asking about every lane of the network, on busy traffic over many steps."""
    checked = []
    real_act = Road.act

    def act_and_compare(road):
        graph = road.network.graph
        lanes = [(a, b, i) for a, to in graph.items() for b, ls in to.items() for i in range(len(ls))]
        for v in road.vehicles:
            for lane_index in lanes + [None]:
                assert road.neighbour_vehicles(v, lane_index) == Road.neighbour_vehicles(road, v, lane_index)
                checked.append(1)
        real_act(road)

    env = ScenarioEnv(scenario, backend_kwargs={"flow_scale": 2.0})
    env.reset(seed=4)
    monkeypatch.setattr(Road, "act", act_and_compare)
    for _ in range(30):
        env.backend.step()
    env.close()
    assert len(checked) > 30 * 10 * 20


@pytest.mark.parametrize("lane", [
    StraightLane([0.0, 0.0], [30.0, 10.0], width=3.5),
    CircularLane([5.0, -2.0], 20.0, 0.3, 2.2, clockwise=True, width=4.0),
    CircularLane([0.0, 0.0], 12.0, 1.0, -4.0, clockwise=False, width=4.0),  # more than half a circle
])
def test_a_lanes_box_holds_every_position_on_the_lane(lane):
    """The box that narrows the neighbour search must hold every position `on_lane`
    accepts with the search's margin, or a leader would go unseen."""
    x0, y0, x1, y1 = _on_lane_box(lane, margin=NEIGHBOUR_MARGIN)
    rng = np.random.default_rng(0)
    lo, hi = np.array([x0, y0]) - 30.0, np.array([x1, y1]) + 30.0
    points = rng.uniform(lo, hi, size=(20000, 2))
    on = [p for p in points if lane.on_lane(p, margin=NEIGHBOUR_MARGIN)]
    assert len(on) > 500
    for p in on:
        assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1
    # ... and positions right at the lane's edges and ends.
    for s in np.linspace(-lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH - 1e-9, 200):
        for lat in (-lane.width / 2 - NEIGHBOUR_MARGIN, lane.width / 2 + NEIGHBOUR_MARGIN):
            p = lane.position(s, lat)
            if lane.on_lane(p, margin=NEIGHBOUR_MARGIN):
                assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1
