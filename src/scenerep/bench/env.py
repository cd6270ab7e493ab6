"""`scenerep bench env`: environment steps/s with and without building the scene state."""

from __future__ import annotations

import time

import numpy as np

from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.scenarios.catalog import PAPER_SCENARIOS


def bench_env(scenarios: list[str] | None, backend: str = "highway", steps: int = 300,
              flow_scale: float = 1.0, frame_skip: int = 1) -> dict:
    """Per scenario, in one run: full env steps/s (simulation + scene state + outcome), the
    bare simulation step on the same traffic, their ratio, the scene state's share of the
    step, and the mean number of vehicles on the road. `flow_scale` multiplies the traffic
    flows, to measure a scenario at a given number of vehicles (the speed target names
    left_turn with at least 16). With `frame_skip` K an env step is K simulation steps: the
    histories are recorded at each, the observation (route search) built once, so the bare
    simulation and the scene state are timed the same way (K steps, K records, one build)."""
    if flow_scale <= 0:
        raise ValueError(f"flow_scale must be > 0, got {flow_scale}")
    if frame_skip < 1:
        raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
    rows = {}
    print(f"{'scenario':<14}{'vehicles':>9}{'env steps/s':>13}{'sim steps/s':>13}{'ratio':>7}{'state %':>9}")
    for name in scenarios or PAPER_SCENARIOS:
        env = ScenarioEnv(scenario=name, backend=backend, backend_kwargs={"flow_scale": flow_scale},
                          frame_skip=frame_skip)
        rng = np.random.default_rng(0)
        full = sim = state = 0.0
        counted = 0
        vehicles = []
        episode = 0
        env.reset(seed=episode)
        while counted < steps:
            action = np.array([rng.uniform(0.0, 1.0), 0.0], dtype=np.float32)
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(action)
            t1 = time.perf_counter()
            full += t1 - t0
            # The bare simulation step, and the scene state alone, on the same traffic.
            inner = env.backend
            for _ in range(frame_skip):
                t2 = time.perf_counter()
                inner.step()
                t3 = time.perf_counter()
                env.builder.record(inner.vehicles())
                t4 = time.perf_counter()
                sim += t3 - t2
                state += t4 - t3
            t5 = time.perf_counter()
            env.builder.observation(inner.lane_graph, env.judge.viable_lanes)
            state += time.perf_counter() - t5
            vehicles.append(len(inner.vehicles().ids))
            counted += 1
            if term or trunc or inner.ego_collided():
                episode += 1
                env.reset(seed=episode)
        env.close()
        r = {
            "flow_scale": flow_scale,
            "frame_skip": frame_skip,
            "vehicles_mean": float(np.mean(vehicles)),
            "env_steps_per_s": counted / full,
            "sim_steps_per_s": counted / sim,
            "ratio_env_over_sim": (counted / full) / (counted / sim),
            "state_share_of_step": state / full,
        }
        rows[name] = r
        print(f"{name:<14}{r['vehicles_mean']:>9.1f}{r['env_steps_per_s']:>13.0f}{r['sim_steps_per_s']:>13.0f}"
              f"{r['ratio_env_over_sim']:>7.2f}{100 * r['state_share_of_step']:>8.1f}%")
    return rows
