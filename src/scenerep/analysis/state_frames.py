"""`scenerep render-state`: the raster frames the image agents (drq, ppo) observe, as PNGs,
while a rule-based driver drives one episode."""

from __future__ import annotations

from pathlib import Path

from scenerep.envs.episode import StepRecord, run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import make_rule_based
from scenerep.scene.raster import RasterConfig, write_png
from scenerep.scene.spaces import BEV


def write_state_frames(out: Path, raster: RasterConfig, *, scenario: str = "left_turn", split: str = "test",
                       episode: int = 0, agent: str = "rdm", steps: int = 30, every: int = 10,
                       frame_skip: int = 3) -> int:
    """Write `step_TTTT.png` every `every` agent steps of episode `episode` (at most
    `steps` steps); returns how many PNGs were written."""
    env = ScenarioEnv(scenario=scenario, split=split, frame_skip=frame_skip, raster=raster)
    out.mkdir(parents=True, exist_ok=True)
    written = 0

    def on_step(step: StepRecord) -> None:
        nonlocal written
        if step.t % every == 0:
            write_png(step.obs[BEV], out / f"step_{step.t:04d}.png")
            written += 1

    try:
        run_episode(env, make_rule_based(agent, env), episode, on_step=on_step, max_steps=steps)
    finally:
        env.close()
    return written
