"""`ScenarioEnv`: one urban scenario as a gymnasium environment, on any backend.

Observation: the paper's scene state (`scenerep.scene.spaces`); with `raster` set, also
the last `frames` bird's-eye raster frames under key "bev" (`scenerep.scene.raster`, for
the image baselines). Action: the hybrid action
(`scenerep.envs.action`). Reward: Eq. 15 (+1 target, -1 collision or leaving the viable
routes, else 0). Every episode ends with one outcome in `info["outcome"]`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from scenerep.backends import make_backend
from scenerep.backends.base import SimError
from scenerep.envs.action import action_space, decode_action
from scenerep.scenarios.catalog import get_scenario
from scenerep.scene.outcome import Outcome, OutcomeJudge, reward
from scenerep.scene.raster import CHANNELS, BevRasterizer, RasterConfig
from scenerep.scene.render import SceneRenderer, routes_world
from scenerep.scene.spaces import BEV, CANDIDATE_ROUTES, ROUTE_MASK, StateConfig, observation_space
from scenerep.scene.state import SceneStateBuilder, from_ego_frame

if TYPE_CHECKING:
    from scenerep.scene.lane_graph import LaneGraph
    from scenerep.scene.world import Mission


def env_observation_space(state: StateConfig, raster: RasterConfig | None = None) -> gym.spaces.Dict:
    """The scene state's Dict space, plus the stacked raster frames when `raster` is set."""
    space = observation_space(state)
    if raster is None:
        return space
    shape = (raster.frames * len(CHANNELS), raster.size, raster.size)
    return gym.spaces.Dict({**space.spaces, BEV: gym.spaces.Box(0, 255, shape, np.uint8)})


class ScenarioEnv(gym.Env):
    """A scenario of the paper with its train or test split.

    `reset(seed=i)` starts episode i of the split (the same traffic for every agent);
    `reset()` without a seed draws the next episode index from the env's generator.
    The agent decides every `frame_skip` simulation steps of 0.1 s.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "left_turn",
        split: str = "train",
        backend: str = "highway",
        frame_skip: int = 1,
        render_mode: str | None = None,
        state: StateConfig | dict | None = None,
        backend_kwargs: dict | None = None,
        raster: RasterConfig | dict | None = None,
        **state_kwargs: Any,
    ) -> None:
        self.spec_ = get_scenario(scenario)
        if split not in self.spec_.splits:
            raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(self.spec_.splits)}")
        if frame_skip < 1:
            raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: 'rgb_array' or None")
        if isinstance(state, dict):
            state = StateConfig(**state)
        self.state_cfg = state or StateConfig(**state_kwargs)
        self.split = split
        self.frame_skip = frame_skip
        self.render_mode = render_mode
        self.backend_name = backend
        self._backend_kwargs = backend_kwargs or {}
        self.backend = make_backend(backend, self.spec_, split, **self._backend_kwargs)
        self.judge = OutcomeJudge(self.backend.lane_graph, self.backend.mission, self.spec_.max_steps)
        self.builder = SceneStateBuilder(self.state_cfg)
        if isinstance(raster, dict):
            raster = RasterConfig(**raster) if raster else None
        self.raster_cfg: RasterConfig | None = raster
        self._rasterizer: BevRasterizer | None = None
        self._frames: deque[np.ndarray] = deque(maxlen=raster.frames if raster else 1)
        self.observation_space = env_observation_space(self.state_cfg, raster)
        self.action_space = action_space()
        self.sim_steps = 0
        self.episode_index = -1
        self._obs: dict[str, np.ndarray] | None = None
        self._done = True
        self._outcome: Outcome | None = None
        self._renderer: SceneRenderer | None = None
        self._ego_lane: tuple[str, float] | None = None
        self._ego_speed = 0.0
        self.episode_seed = -1

    @property
    def scenario(self) -> str:
        return self.spec_.name

    def config(self) -> dict:
        """Everything that defines this environment, for a run's saved config."""
        return {
            "scenario": self.spec_.name,
            "split": self.split,
            "backend": self.backend_name,
            "frame_skip": self.frame_skip,
            "state": asdict(self.state_cfg),
            "backend_kwargs": dict(self._backend_kwargs),
            "raster": asdict(self.raster_cfg) if self.raster_cfg is not None else None,
        }

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            index = int(seed)
        else:
            index = int(self.np_random.integers(0, 2**30))
        self.episode_index = index
        self.episode_seed = self.spec_.episode_seed(self.split, index)
        try:
            self.backend.reset(self.episode_seed)
        except SimError:
            self._rebuild_backend()
            self.backend.reset(self.episode_seed)
        self.builder.reset()
        self._record(self.backend.vehicles())
        self._ego_lane = self.backend.ego_lane()
        self.sim_steps = 0
        self._done = False
        self._outcome = None
        self._frames.clear()
        self._obs = self._observe()
        return self._obs, self._info(None)

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        target_speed, lane_change = decode_action(action)
        outcome = None
        for _ in range(self.frame_skip):
            self.backend.act(target_speed, lane_change)
            try:
                self.backend.step()
            except SimError as exc:
                outcome = Outcome.SIM_ERROR
                self._sim_error = str(exc)
                self._rebuild_backend()
                break
            self.sim_steps += 1
            self._record(self.backend.vehicles())
            self._ego_lane = self.backend.ego_lane()
            outcome = self.judge.judge(
                self._ego_lane,
                self.backend.ego_collided(),
                self.backend.ego_off_road(),
                self.sim_steps,
            )
            if outcome is not None:
                break
        if outcome is not Outcome.SIM_ERROR:
            self._obs = self._observe()
        self._done = outcome is not None
        self._outcome = outcome
        terminated = bool(outcome is not None and outcome.terminated)
        truncated = bool(outcome is not None and outcome.truncated)
        return self._obs, reward(outcome), terminated, truncated, self._info(outcome)

    def scene_map(self) -> tuple[LaneGraph, Mission]:
        """The lane graph and the ego's mission: what a rule-based driver reads."""
        return self.backend.lane_graph, self.backend.mission

    def render(self) -> np.ndarray | None:
        """With `render_mode="rgb_array"`, the current state as `evaluate --render` draws it
        (`scene.render.SceneRenderer`, the same for every backend): the whole map, every
        vehicle, the ego's candidate routes, a caption and, at the end, the outcome."""
        if self.render_mode != "rgb_array":
            return None
        if self._obs is None:
            raise RuntimeError("render() before reset(): there is no state to draw yet")
        graph = self.backend.lane_graph
        if self._renderer is None or self._renderer.graph is not graph:
            self._renderer = SceneRenderer(graph, self.backend.mission)
        info = self._info(self._outcome)
        caption = [f"{self.spec_.name} / {self.split} / episode {self.episode_index}",
                   f"t {info['time_s']:.1f} s   speed {info['ego_speed']:.1f} m/s"]
        outcome = self._outcome.value if self._outcome is not None else None
        return self._renderer.frame(self.builder.current_vehicles(), routes_world(self._obs, info["ego_pose"]),
                                    caption, outcome)

    def close(self) -> None:
        self.backend.close()

    # ---------------------------------------------------------------- internals
    def _rebuild_backend(self) -> None:
        """A crashed simulator is closed and built anew; the next reset starts cleanly."""
        try:
            self.backend.close()
        finally:
            self.backend = make_backend(self.backend_name, self.spec_, self.split, **self._backend_kwargs)

    def _record(self, vehicles) -> None:
        """Add this step's vehicles to the history (and keep the ego's speed for `info`)."""
        self.builder.record(vehicles)
        self._ego_speed = float(np.hypot(*vehicles.velocity_N2[0]))

    def _observe(self) -> dict[str, np.ndarray]:
        obs = self.builder.observation(self.backend.lane_graph, self.judge.viable_lanes)
        if self.raster_cfg is not None:
            obs[BEV] = self._raster_stack(obs)
        return obs

    def _raster_stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Render this decision step's frame and stack the last `frames` (oldest first);
        at an episode start the first frame fills the stack."""
        graph = self.backend.lane_graph
        if self._rasterizer is None or self._rasterizer.graph is not graph:
            self._rasterizer = BevRasterizer(graph, self.raster_cfg)
        pose = self.builder.ego_world_pose()
        routes = []
        for route_P3, mask_P in zip(obs[CANDIDATE_ROUTES][0], obs[ROUTE_MASK][0]):
            pts = route_P3[mask_P.astype(bool), :2]
            if len(pts) >= 2:
                routes.append(from_ego_frame(pts, None, pose)[0])
        frame = self._rasterizer.render(pose, self.builder.current_vehicles(), routes)
        if not self._frames:
            self._frames.extend([frame] * self._frames.maxlen)
        else:
            self._frames.append(frame)
        return np.concatenate(list(self._frames), axis=0)

    def _info(self, outcome: Outcome | None) -> dict[str, Any]:
        x, y, h = self.builder.ego_world_pose()
        info: dict[str, Any] = {
            "scenario": self.spec_.name,
            "episode_index": self.episode_index,
            "episode_seed": self.episode_seed,
            "sim_steps": self.sim_steps,
            "time_s": self.sim_steps * self.backend.dt,
            "ego_pose": np.array([x, y, h]),
            "ego_speed": self._ego_speed,
            "ego_lane": self._ego_lane[0] if self._ego_lane is not None else None,
            "ego_lane_s": self._ego_lane[1] if self._ego_lane is not None else None,
            "outcome": outcome.value if outcome is not None else None,
        }
        if outcome is Outcome.SUCCESS:
            info["completion_time_s"] = self.sim_steps * self.backend.dt
        return info
