"""Evaluation of any policy on a scenario split: eval.json, episodes.csv, trajectories, videos.

Every agent meets the same episodes: episode i of a split always has the same seed.
Videos are drawn by the one scene renderer (`scenerep.scene.render`) from the lane graph
and vehicle states, never by a simulator's viewer; MP4 where `imageio-ffmpeg` is installed,
GIF otherwise.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

import scenerep
from scenerep.envs.action import LANE_LEFT, LANE_RIGHT, decode_action
from scenerep.envs.episode import EpisodeResult, Policy, StepRecord, run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.files import git_commit
from scenerep.registry import RULE_BASED_NEIGHBOURS, make_rule_based
from scenerep.runs import flat_settings, load_run_policy, run_env_kwargs
from scenerep.scene.outcome import outcome_rates
from scenerep.scene.render import LegendItem, RenderConfig, SceneRenderer, routes_world
from scenerep.scene.world import VehicleStates


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class SceneFrame:
    """What one video frame shows: a decision state with the action chosen in it, or the
    episode's last state (no observation, no action) with its outcome."""

    t: int
    """Decision index (the last frame: the number of decisions)."""
    vehicles: VehicleStates
    """Every vehicle in that state, the ego at index 0 (world frame)."""
    observed: np.ndarray
    """Indices into `vehicles` of the observation's rows: the ego, then the neighbours."""
    trail: np.ndarray
    """The ego's positions so far, [P, 2]."""
    info: dict[str, Any]
    obs: dict[str, np.ndarray] | None = None
    action: np.ndarray | None = None
    outcome: str | None = None


def action_text(action: np.ndarray) -> str:
    """An action as people read it: `8.0 m/s, keep lane`."""
    speed, lane = decode_action(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
    return f"{speed:.1f} m/s, " + {LANE_LEFT: "change left", LANE_RIGHT: "change right"}.get(lane, "keep lane")


class EpisodeVideo:
    """`run_episode` observers that render a frame of every decision state (the state the
    policy acted on, its routes and the action it chose) and of the last state (with the
    outcome). Rendering reads the env's recorded vehicles only (`env.builder`): what the
    agent observes and every random generator stay untouched.

    `draw(renderer, frame)` makes the image of a `SceneFrame` (default: `scene_frame`,
    the whole map); the renderer, with its static road layer, is built once per lane graph
    (with `config` and extra `legend` entries)."""

    def __init__(self, env: ScenarioEnv, title: str = "",
                 draw: Callable[[SceneRenderer, SceneFrame], np.ndarray] | None = None,
                 config: RenderConfig | None = None, legend: tuple[LegendItem, ...] = ()) -> None:
        self.env = env
        self.title = title
        self.draw = draw or self.scene_frame
        self.config = config or RenderConfig()
        self.legend = legend
        self.frames: list[np.ndarray] = []
        self._renderer: SceneRenderer | None = None
        self._state: tuple[VehicleStates, np.ndarray] | None = None
        self._trail: list[np.ndarray] = []

    @property
    def renderer(self) -> SceneRenderer:
        """The renderer of the env's current lane graph (built when the graph changes)."""
        graph = self.env.backend.lane_graph
        if self._renderer is None or self._renderer.graph is not graph:
            self._renderer = SceneRenderer(graph, self.env.backend.mission, self.config, self.legend)
        return self._renderer

    def caption(self, frame: SceneFrame) -> list[str]:
        """Two caption lines: title, scenario, split and episode; time, speed and action."""
        info = frame.info
        head = f"{self.title}  " if self.title else ""
        line1 = f"{head}{info['scenario']} / {self.env.split} / episode {info['episode_index']}"
        line2 = f"t {info['time_s']:.1f} s   step {frame.t}   speed {info['ego_speed']:.1f} m/s"
        if frame.action is not None:
            line2 += f"   action {action_text(frame.action)}"
        return [line1, line2]

    def scene_frame(self, renderer: SceneRenderer, frame: SceneFrame) -> np.ndarray:
        """The default image: the whole map with the ego's candidate routes and trail."""
        routes = routes_world(frame.obs, frame.info["ego_pose"]) if frame.obs is not None else []
        return renderer.frame(frame.vehicles, routes, self.caption(frame), frame.outcome, frame.trail)

    def _snapshot(self) -> None:
        builder = self.env.builder
        vehicles = builder.current_vehicles()
        self._state = (vehicles, builder.observed_indices())
        self._trail.append(np.asarray(vehicles.position_N2[0], dtype=np.float64).copy())

    def on_reset(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        """Start an episode: forget the last one's frames, keep the first state."""
        self.frames = []
        self._trail = []
        self._snapshot()

    def on_step(self, step: StepRecord) -> None:
        """Render the state `step.obs` was observed in, with `step.action`; then keep the
        next state, and render it too if the episode ended."""
        if self._state is None:
            raise RuntimeError("EpisodeVideo.on_step before on_reset: pass both to run_episode")
        vehicles, observed = self._state
        trail = np.array(self._trail)
        self.frames.append(self.draw(self.renderer, SceneFrame(step.t, vehicles, observed, trail, step.info,
                                                               step.obs, step.action)))
        self._snapshot()
        if step.terminated or step.truncated:
            vehicles, observed = self._state
            self.frames.append(self.draw(self.renderer, SceneFrame(
                step.t + 1, vehicles, observed, np.array(self._trail), step.next_info,
                outcome=step.next_info.get("outcome"))))


def record_episode(env: ScenarioEnv, policy: Policy, index: int, traj_path: Path | None,
                   video: EpisodeVideo | None = None) -> EpisodeResult:
    """One evaluation episode of `policy`: its per-step trajectory log goes to `traj_path`,
    and with `video`, a frame of every decision state and of the last state."""
    rows: list[tuple] = []

    def on_step(step: StepRecord) -> None:
        x, y, h = step.info["ego_pose"]
        rows.append((step.info["sim_steps"], x, y, h, step.info["ego_speed"],
                     float(step.action[0]), float(step.action[1])))
        if video is not None:
            video.on_step(step)

    result = run_episode(env, policy, index, on_step=on_step,
                         on_reset=video.on_reset if video is not None else None)
    if traj_path is not None:
        traj_path.parent.mkdir(parents=True, exist_ok=True)
        with open(traj_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["sim_step", "x", "y", "heading", "speed", "action_speed", "action_lane"])
            w.writerows(rows)
        result.trajectory = traj_path.name
    return result


#: What an evaluation writes into its folder (and, to overwrite one, removes first).
OUTPUTS = ("eval.json", "episodes.csv", "trajectories", "videos")


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """Make `out` ready for an evaluation's files before any episode runs: a folder
    (created if missing) that is writable and holds no earlier evaluation, unless
    `overwrite`, which removes the earlier one's `OUTPUTS` (and nothing else)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    if out.is_dir():
        earlier = [name for name in OUTPUTS if (out / name).exists()]
        if earlier and not overwrite:
            raise ValueError(f"--out {out} holds an earlier evaluation ({', '.join(earlier)}); "
                             "pass --overwrite to replace it, or choose another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: the folder is not writable")
    for name in OUTPUTS:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def summarise(results: list[EpisodeResult], meta: dict[str, Any]) -> dict[str, Any]:
    """Rates over the episodes without a simulator error, with a Wilson interval."""
    ok = [r for r in results if r.outcome != "sim_error"]
    n = len(ok)
    succ = [r for r in ok if r.outcome == "success"]
    times = [r.completion_time_s for r in succ if r.completion_time_s is not None]
    return {
        **meta,
        "episodes": len(results),
        **outcome_rates([r.outcome for r in ok]),
        "sim_errors": len(results) - n,
        "success_ci95": list(wilson_interval(len(succ), n)),
        "completion_time_s": {"mean": float(np.mean(times)), "std": float(np.std(times))} if times else None,
        "mean_return": float(np.mean([r.episode_return for r in ok])) if ok else 0.0,
        "mean_steps": float(np.mean([r.steps for r in ok])) if ok else 0.0,
        "wall_s": float(sum(r.wall_s for r in results)),
        "scenerep_version": scenerep.__version__,
        "git_commit": git_commit(),
    }


def evaluate(
    make_policy: Callable[[ScenarioEnv], Policy],
    scenario: str,
    split: str = "test",
    episodes: int = 50,
    seed: int = 0,
    out_dir: str | Path | None = None,
    backend: str = "highway",
    render: int = 0,
    agent_name: str = "agent",
    env_kwargs: dict | None = None,
    progress: bool = True,
    run_info: dict[str, Any] | None = None,
    overwrite: bool = True,
) -> dict[str, Any]:
    """Evaluate a policy on episodes 0..episodes-1 of a split; write the result files.

    `seed` seeds the policy's own randomness (numpy and torch); the episodes themselves
    are fixed by the split. `run_info` (a trained agent's training seed, checkpoint and
    settings) goes into eval.json as `run`, so results can be grouped over seeds.
    `out_dir` is checked before the first episode (`prepare_out_dir`): with `overwrite`
    False a folder holding an earlier evaluation is an error (the CLI's default), else
    the earlier one's files are removed, so no stale trajectory or video stays behind.
    """
    import torch

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if render < 0:
        raise ValueError(f"render must be >= 0, got {render}")
    if out_dir is not None:
        prepare_out_dir(Path(out_dir), overwrite)

    np.random.seed(seed)
    torch.manual_seed(seed)
    env = ScenarioEnv(scenario=scenario, split=split, backend=backend, **(env_kwargs or {}))
    policy = make_policy(env)
    video = EpisodeVideo(env, agent_name) if render else None
    env_config = env.config()
    out = Path(out_dir) if out_dir is not None else None
    results: list[EpisodeResult] = []
    iterator = range(episodes)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"{agent_name} {scenario}/{split}", unit="ep")
    for i in iterator:
        traj = out / "trajectories" / f"episode_{i:04d}.csv" if out is not None else None
        res = record_episode(env, policy, i, traj, video if i < render else None)
        results.append(res)
        if video is not None and i < render and out is not None:
            write_video(video.frames, out / "videos" / f"episode_{i:04d}_{res.outcome}", video_fps(env))
    env.close()
    meta = {"scenario": scenario, "backend": backend, "agent": agent_name, "split": split, "seed": seed}
    summary = summarise(results, meta)
    summary["env"] = env_config  # frame skip, state sizes, backend settings: what was evaluated
    if run_info is not None:
        summary["run"] = run_info
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "episodes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "seed", "outcome", "steps", "completion_time_s", "return", "trajectory"])
            for r in results:
                w.writerow([r.index, r.seed, r.outcome, r.steps,
                            "" if r.completion_time_s is None else f"{r.completion_time_s:.1f}",
                            f"{r.episode_return:.3f}", f"trajectories/{r.trajectory}"])
        (out / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def evaluate_run(run: Path, checkpoint: str = "best", *, scenario: str | None = None, backend: str | None = None,
                 split: str = "test", episodes: int = 50, seed: int = 0, out_dir: Path | None = None,
                 render: int = 0, backend_overrides: dict | None = None, device: str = "auto",
                 progress: bool = True, frame_skip: int | None = None, overwrite: bool = True) -> dict[str, Any]:
    """Evaluate a training run's `best` or `last` checkpoint on the frame skip, state sizes,
    raster frames and traffic settings it was trained with (`backend_overrides` changes
    the latter); scenario and backend default to the run's. eval.json names the run.
    A `frame_skip` other than the run's is an error: the policy learned at its own."""
    make_policy, agent_name, run_cfg = load_run_policy(Path(run), checkpoint, device)
    env_kwargs = run_env_kwargs(run_cfg)
    if frame_skip is not None and frame_skip != env_kwargs["frame_skip"]:
        raise ValueError(f"--frame-skip {frame_skip} differs from run {run}'s frame skip {env_kwargs['frame_skip']}: "
                         "a run is evaluated at the frame skip it learned with (leave --frame-skip out)")
    env_kwargs["backend_kwargs"].update(backend_overrides or {})
    run_info = {"seed": run_cfg["train"]["seed"], "checkpoint": run_cfg["checkpoint"],
                "settings": flat_settings(run_cfg)}
    return evaluate(make_policy, scenario or run_cfg["env"]["scenario"], split, episodes, seed, out_dir,
                    backend or run_cfg["env"]["backend"], render, agent_name, env_kwargs, progress, run_info,
                    overwrite)


def evaluate_rule_based(agent: str, scenario: str = "left_turn", *, backend: str = "highway", split: str = "test",
                        episodes: int = 50, seed: int = 0, out_dir: Path | None = None, render: int = 0,
                        frame_skip: int = 1, backend_kwargs: dict | None = None, n_neighbours: int | None = None,
                        progress: bool = True, overwrite: bool = True) -> dict[str, Any]:
    """Evaluate rule-based driver `agent` (random, rdm, careful); it observes `n_neighbours`
    neighbours (default: the driver's own, `RULE_BASED_NEIGHBOURS`). `seed` seeds `random`."""
    env_kwargs: dict[str, Any] = {"frame_skip": frame_skip, "backend_kwargs": dict(backend_kwargs or {})}
    n = n_neighbours if n_neighbours is not None else RULE_BASED_NEIGHBOURS.get(agent)
    if n is not None:
        env_kwargs["state"] = {"n_neighbours": n}

    def make_policy(env: ScenarioEnv) -> Policy:
        return make_rule_based(agent, env, seed)

    return evaluate(make_policy, scenario, split, episodes, seed, out_dir, backend, render, agent, env_kwargs,
                    progress, overwrite=overwrite)


def video_extension() -> str:
    """".mp4" where `imageio-ffmpeg` is installed (small files, any length), else ".gif"."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return ".gif"
    return ".mp4"


def video_fps(env: ScenarioEnv, speedup: float = 2.0) -> float:
    """Frames per second that play an episode of one frame per decision at `speedup` x real time."""
    return speedup / (env.frame_skip * env.backend.dt)


def write_video(frames: list[np.ndarray], path: Path, fps: float = 10.0) -> Path:
    """Write RGB frames [H, W, 3] as `path` + `video_extension()` (a suffix already on
    `path` is replaced) and return that path. Every frame is kept at full size; frames
    are padded to a multiple of 16 px (what video codecs work in)."""
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    path = Path(path)
    path = path.with_name(path.name.removesuffix(path.suffix) if path.suffix in (".gif", ".mp4") else path.name)
    path = path.with_name(path.name + video_extension())
    path.parent.mkdir(parents=True, exist_ok=True)
    h = max(f.shape[0] for f in frames)
    w = max(f.shape[1] for f in frames)
    h, w = h + (-h % 16), w + (-w % 16)

    def padded(f: np.ndarray) -> np.ndarray:
        if f.shape[:2] == (h, w):
            return f
        out = np.empty((h, w, 3), np.uint8)
        out[:] = f[0, 0]
        out[: f.shape[0], : f.shape[1]] = f
        return out

    if path.suffix == ".mp4":
        import imageio.v2 as imageio

        with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", quality=7,
                                macro_block_size=16, ffmpeg_log_level="error",
                                output_params=["-preset", "veryfast"]) as writer:
            for f in frames:
                writer.append_data(padded(f))
    else:
        from PIL import Image

        # One palette for the whole GIF, from a few frames (the road dominates every frame):
        # quantising each frame on its own is ~10x slower and makes the road's colours flicker.
        sample = [padded(frames[i]) for i in np.linspace(0, len(frames) - 1, min(len(frames), 4)).astype(int)]
        palette = Image.fromarray(np.concatenate(sample, 0)).quantize(255, Image.Quantize.MEDIANCUT)
        images = [Image.fromarray(padded(f)).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000.0 / fps), loop=0)
    return path


def format_table(summary: dict[str, Any]) -> str:
    """A one-row text table of an evaluation summary."""
    lo, hi = summary["success_ci95"]
    ct = summary["completion_time_s"]
    ct_s = f"{ct['mean']:.1f}±{ct['std']:.1f}" if ct else "-"
    a = max(14, len(str(summary["agent"])) + 2)  # the longest preset name (scenerep-authors) keeps a gap
    head = (f"{'agent':<{a}}{'scenario':<14}{'split':<6}{'eps':>4}  {'succ%':>6} {'95% CI':>12}  {'coll%':>6} "
            f"{'stag%':>6} {'off%':>5}  {'time s':>9}")
    row = (
        f"{summary['agent']:<{a}}{summary['scenario']:<14}{summary['split']:<6}{summary['episodes']:>4}  "
        f"{100 * summary['success_rate']:6.1f} {f'[{100 * lo:.0f},{100 * hi:.0f}]':>12}  "
        f"{100 * summary['collision_rate']:6.1f} {100 * summary['stagnation_rate']:6.1f} "
        f"{100 * summary['off_route_rate']:5.1f}  {ct_s:>9}"
    )
    return head + "\n" + row


def markdown_table(summaries: list[dict[str, Any]]) -> str:
    """A Markdown table of evaluation summaries (one row each), for the README."""
    lines = [
        "| agent | scenario | split | episodes | success % [95% CI] | collision % | stagnation % "
        "| off-route % | completion s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lo, hi = s["success_ci95"]
        ct = s["completion_time_s"]
        ct_s = f"{ct['mean']:.1f} ± {ct['std']:.1f}" if ct else "-"
        lines.append(
            f"| {s['agent']} | {s['scenario']} | {s['split']} | {s['episodes']} | "
            f"{100 * s['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {100 * s['collision_rate']:.0f} | "
            f"{100 * s['stagnation_rate']:.0f} | {100 * s['off_route_rate']:.0f} | {ct_s} |"
        )
    return "\n".join(lines)
