"""`scenerep analyze attention` (the paper's attention figure): the MST's attention weights
drawn on the scene, one panel per level, for every decision of one episode (a video) and
as stills at chosen decisions.

Panels (each a window around the ego, from the one scene renderer):

- aggregation level: the ego's weights over itself (ring) and its observed neighbours
  (lines from the ego), `attention["aggregation"]`;
- cross-modality level: each observed neighbour's weights over its own candidate routes,
  `attention["cross"]`;
- output level: the ego's weights over its candidate routes, `attention["output"]`.

A weight is drawn by colour (plasma, 0 dark to 1 bright) and width, and printed; weights
are the mean over heads (attention.csv also has every head's). The weights come from the
encoder's forward pass on the very observation the policy acted on (`return_attention`);
computing them touches no random generator, so the episode is the one `evaluate` drives.
Levels an ablated MST does not have are left out."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from scenerep.analysis.evals import write_csv, write_markdown
from scenerep.envs.episode import run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.evaluation import EpisodeVideo, SceneFrame, video_fps, write_video
from scenerep.models.mst import MultiStageTransformer
from scenerep.registry import PRESETS
from scenerep.runs import RunPolicy, load_agent, run_env_kwargs
from scenerep.scene.render import PANEL, TEXT, LegendItem, RenderConfig, SceneRenderer, routes_world, text_at
from scenerep.scene.spaces import OBS_KEYS

LEVELS = ("aggregation", "cross", "output")
TITLES = {"aggregation": "aggregation level: ego -> vehicles",
          "cross": "cross-modality level: neighbour -> its routes",
          "output": "output level: ego -> its routes"}
_LUT = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_PLASMA)[:, 0, ::-1].copy()
"""RGB of weight w at index round(255 w)."""
_TITLE_H = 24


def weight_colour(w: float) -> tuple[int, int, int]:
    """The colour of an attention weight in [0, 1]."""
    c = _LUT[round(255 * float(np.clip(w, 0.0, 1.0)))]
    return int(c[0]), int(c[1]), int(c[2])


def mst_agents() -> list[str]:
    """The SAC-family agents whose encoder is the MST (the ones with attention to show)."""
    return [name for name, flags in PRESETS.items() if flags["encoder"] == "mst"]


def attention_of(encoder: MultiStageTransformer, obs: dict[str, np.ndarray], device: Any) -> dict[str, np.ndarray]:
    """Per-head weights of the levels drawn here for one observation: aggregation [H, n+1],
    cross [n, H, N_k], output [H, N_k] (the levels the encoder has)."""
    import torch

    with torch.no_grad():
        obs_t = {k: torch.as_tensor(np.asarray(obs[k]), device=device)[None] for k in OBS_KEYS}
        _, attn = encoder(obs_t, return_attention=True)
    return {k: v[0].float().cpu().numpy() for k, v in attn.items() if k in LEVELS}


class AttentionFrames:
    """The `draw` of an `EpisodeVideo`: a frame of one panel per attention level around the
    ego, with the caption under them; it also keeps every weight for attention.csv."""

    def __init__(self, encoder: MultiStageTransformer, device: Any, video: EpisodeVideo,
                 window_m: tuple[float, float] = (60.0, 40.0)) -> None:
        self.encoder = encoder
        self.device = device
        self.video = video
        self.window_m = window_m
        self.rows: list[dict[str, object]] = []
        self.levels = [lv for lv in LEVELS if self._has(lv)]

    def _has(self, level: str) -> bool:
        enc = self.encoder
        return {"aggregation": True, "cross": enc.use_routes, "output": enc.use_ego_routes}[level]

    def _label(self, frame: SceneFrame, row: int) -> str:
        return "ego" if row == 0 else f"vehicle {int(frame.vehicles.ids[frame.observed[row]])}"

    def _record(self, frame: SceneFrame, level: str, query: str, key: str, w_H: np.ndarray) -> None:
        base = {"step": frame.t, "time_s": round(float(frame.info["time_s"]), 2), "level": level,
                "query": query, "key": key}
        self.rows.append({**base, "head": "mean", "weight": float(np.mean(w_H))})
        self.rows += [{**base, "head": str(h), "weight": float(w)} for h, w in enumerate(w_H)]

    def _region(self, frame: SceneFrame, level: str) -> tuple[np.ndarray, float]:
        """(centre, zoom) of a panel's window: `window_m` around the ego, zoomed out (zoom > 1)
        around every observed neighbour (and, cross-modality, their routes) where they lie outside."""
        ego = np.asarray(frame.vehicles.position_N2[0], dtype=np.float64)
        if level == "output" or frame.obs is None:
            return ego, 1.0
        pts = [np.asarray(frame.vehicles.position_N2[i], dtype=np.float64)[None] for i in frame.observed]
        if level == "cross":
            pts += [x for row in range(1, len(frame.observed))
                    for x in routes_world(frame.obs, frame.info["ego_pose"], row) if len(x)]
        pts = np.concatenate(pts)
        half = 0.5 * np.asarray(self.window_m) - 6.0
        if np.all(np.abs(pts - ego) <= half):
            return ego, 1.0
        lo, hi = pts.min(0) - 6.0, pts.max(0) + 6.0
        return 0.5 * (lo + hi), float(max(1.0, *((hi - lo) / np.asarray(self.window_m))))

    def _weighted_routes(self, r: SceneRenderer, img: np.ndarray, routes: Sequence[np.ndarray], w_K: np.ndarray,
                         zoom: float, labels: list[tuple[np.ndarray, str]]) -> None:
        for k, (route, w) in enumerate(zip(routes, w_K)):
            if len(route) == 0:
                continue
            r.polyline(img, route, weight_colour(w), round(zoom * (1 + w * 0.8 * r.px_per_m)))
            for p in route:
                r.dot(img, p, zoom * 0.25 * r.px_per_m, weight_colour(w))
            labels.append((route[min(len(route) - 1, len(route) * (k + 1) // (len(routes) + 1))], f"{w:.2f}"))

    def panel(self, r: SceneRenderer, frame: SceneFrame, level: str, attn: dict[str, np.ndarray] | None) -> np.ndarray:
        """One level's map panel (with its title strip): a window around the ego, zoomed out
        to show every observed neighbour where the level is about them."""
        img = r.static[: r.map_height].copy()
        vehicles, observed, obs = frame.vehicles, frame.observed, frame.obs
        ego_xy = np.asarray(vehicles.position_N2[0], dtype=np.float64)
        centre, zoom = self._region(frame, level)
        labels: list[tuple[np.ndarray, str]] = []
        if attn is not None and obs is not None:
            pose = frame.info["ego_pose"]
            if level == "aggregation":
                w_HN = attn["aggregation"]
                for row in range(1, len(observed)):
                    w = float(w_HN[:, row].mean())
                    xy = np.asarray(vehicles.position_N2[observed[row]], dtype=np.float64)
                    r.polyline(img, np.stack([ego_xy, xy]), weight_colour(w),
                               round(zoom * (1 + w * 0.8 * r.px_per_m)))
                    labels.append((xy, f"{w:.2f}"))
                for row in range(len(observed)):
                    self._record(frame, level, "ego", self._label(frame, row), w_HN[:, row])
            elif level == "cross":
                w_nHK = attn["cross"]
                for row in range(1, len(observed)):
                    routes = routes_world(obs, pose, row)
                    if not any(len(x) for x in routes):
                        continue  # no route: the neighbour's token is its motion token alone
                    self._weighted_routes(r, img, routes, w_nHK[row - 1].mean(0), zoom, labels)
                    for k, route in enumerate(routes):
                        if len(route):
                            self._record(frame, level, self._label(frame, row), f"route {k}", w_nHK[row - 1, :, k])
            else:
                w_HK = attn["output"]
                routes = routes_world(obs, pose, 0)
                self._weighted_routes(r, img, routes, w_HK.mean(0), zoom, labels)
                for k, route in enumerate(routes):
                    if len(route):
                        self._record(frame, level, "ego", f"route {k}", w_HK[:, k])
        r.vehicles(img, vehicles)
        if level == "aggregation" and attn is not None:
            w0 = float(attn["aggregation"][:, 0].mean())
            r.dot(img, ego_xy, 0.45 * max(vehicles.length_N[0], 4.0) * r.px_per_m * zoom, weight_colour(w0),
                  max(2, round(2 * zoom)))
        c0, r0, w, h = r.window_box(centre, self.window_m[0] * zoom, self.window_m[1] * zoom)
        win = r.window(img, centre, self.window_m[0] * zoom, self.window_m[1] * zoom)
        out_w, out_h = r.window_box(centre, *self.window_m)[2:]
        if (w, h) != (out_w, out_h):
            win = cv2.resize(win, (out_w, out_h), interpolation=cv2.INTER_AREA)
        scale = out_w / w

        def at(xy: np.ndarray) -> np.ndarray:
            return (r.to_px(xy) - (c0, r0)) * scale

        for xy, text in labels:
            text_at(win, at(xy) + (-14, -9), text)
        if level == "aggregation" and attn is not None:
            text_at(win, at(ego_xy) + (-64, 4), f"self {float(attn['aggregation'][:, 0].mean()):.2f}")
        title = np.empty((_TITLE_H, win.shape[1], 3), np.uint8)
        title[:] = PANEL
        heading = TITLES[level] if attn is not None else f"{TITLES[level]} (episode over)"
        if zoom > 1.0:
            heading += f"  (zoomed out x{zoom:.1f})"
        cv2.putText(title, heading, (8, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)
        return np.concatenate([title, win], 0)

    def __call__(self, r: SceneRenderer, frame: SceneFrame) -> np.ndarray:
        attn = attention_of(self.encoder, frame.obs, self.device) if frame.obs is not None else None
        panels = [self.panel(r, frame, level, attn) for level in self.levels]
        sep = np.empty((panels[0].shape[0], 4, 3), np.uint8)
        sep[:] = PANEL
        top = np.concatenate([x for p in panels for x in (p, sep)][:-1], 1)
        width = top.shape[1] + (-top.shape[1] % 16)
        if width != top.shape[1]:
            pad = np.empty((top.shape[0], width - top.shape[1], 3), np.uint8)
            pad[:] = PANEL
            top = np.concatenate([top, pad], 1)
        bottom = r.panel(width).copy()
        r.caption(bottom, self.video.caption(frame), frame.outcome)
        return np.concatenate([top, bottom], 0)


def parse_steps(text: str | None) -> list[int] | None:
    """`10,50,...` -> [10, 50, ...] (decision indices, >= 0); None stays None."""
    if text is None:
        return None
    try:
        steps = sorted({int(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise ValueError(f"--steps must be decision indices separated by commas, like 10,50; got {text!r}") from None
    if not steps or steps[0] < 0:
        raise ValueError(f"--steps must be decision indices >= 0, got {text!r}")
    return steps


def analyze_attention(run: Path, scenario: str | None, episode: int, out: Path, *, steps: Sequence[int] | None = None,
                      split: str = "test", checkpoint: str = "best", device: str = "cpu",
                      window_m: tuple[float, float] = (60.0, 40.0), px_per_m: float = 8.0) -> dict[str, Any]:
    """Drive test episode `episode` with the run's policy; write attention_step_TTTT.png at
    `steps` (default: 4 decisions spread over the episode), the video of every decision,
    attention.csv (every weight) and attention.md (the stills' mean weights) into `out`."""
    agent, config = load_agent(Path(run), checkpoint, device)
    if not isinstance(getattr(agent, "encoder", None), MultiStageTransformer):
        raise ValueError(  # noqa: TRY004  (bad input: the CLI's one-line error)f"{run}: agent {config['train']['agent']!r} has no MST encoder, so no attention to show; "
                         f"valid agents: {', '.join(mst_agents())}")
    agent.encoder.eval()
    scenario = scenario or config["env"]["scenario"]
    env = ScenarioEnv(scenario=scenario, split=split, backend=config["env"]["backend"], **run_env_kwargs(config))
    legend = (LegendItem("attention weight (colour, width)", weight_colour(0.75), "line"),)
    video = EpisodeVideo(env, f"{config['train']['agent']} attention", config=RenderConfig(px_per_m=px_per_m),
                         legend=legend)
    draw = AttentionFrames(agent.encoder, agent.device, video, window_m)
    video.draw = draw
    try:
        result = run_episode(env, RunPolicy(agent), episode, on_step=video.on_step, on_reset=video.on_reset)
        fps = video_fps(env)
    finally:
        env.close()
    decisions = len(video.frames) - 1
    wanted = list(steps) if steps is not None else sorted({round(x) for x in np.linspace(0, decisions - 1, 4)})
    kept = [t for t in wanted if t < decisions]
    if not kept:
        raise ValueError(f"--steps {','.join(map(str, wanted))}: episode {episode} has only {decisions} decisions "
                         f"(0..{decisions - 1})")
    out.mkdir(parents=True, exist_ok=True)
    import imageio.v3 as iio

    stills = []
    for t in kept:
        path = out / f"attention_step_{t:04d}.png"
        iio.imwrite(path, video.frames[t])
        stills.append(path)
    movie = write_video(video.frames, out / f"attention_episode_{episode:04d}_{result.outcome}", fps)
    write_csv(draw.rows, out / "attention.csv",
              ("step", "time_s", "level", "query", "key", "head", "weight"))
    md = [{"step": r["step"], "time_s": r["time_s"], "level": r["level"], "query": r["query"], "key": r["key"],
           "weight (mean over heads)": r["weight"]} for r in draw.rows if r["head"] == "mean" and r["step"] in kept]
    if md:
        write_markdown(md, out / "attention.md", f"MST attention weights, {scenario} {split} episode {episode} "
                       f"({config['train']['agent']}, {result.outcome}), at decisions {', '.join(map(str, kept))}")
    return {"stills": stills, "video": movie, "decisions": decisions, "skipped": [t for t in wanted if t >= decisions],
            "outcome": result.outcome, "csv": out / "attention.csv"}
