"""The scene renderer: the whole road in every frame from one static layer, the dynamic layer
only where vehicles, routes and the caption are, junction areas from the lane graph, videos
that read back, rendering that leaves the episode untouched, and its speed (printed)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from scenerep.envs.episode import run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.evaluation import EpisodeVideo, video_extension, write_video
from scenerep.registry import make_rule_based
from scenerep.scene.render import BACKGROUND, SceneRenderer, junction_lanes, routes_world


def states(scenario: str, steps: int, frame_skip: int = 3) -> tuple[ScenarioEnv, list]:
    """(env, [(vehicles, ego routes, caption)] of `steps` decisions of the RDM)."""
    env = ScenarioEnv(scenario=scenario, split="test", frame_skip=frame_skip)
    driver = make_rule_based("rdm", env)
    obs, info = env.reset(seed=0)
    out = []
    for t in range(steps):
        out.append((env.builder.current_vehicles(), routes_world(obs, info["ego_pose"]),
                    [f"{scenario} step {t}", f"t {info['time_s']:.1f} s"]))
        obs, _, term, trunc, info = env.step(driver.act(obs, info))
        if term or trunc:
            break
    return env, out


def dynamic_mask(r: SceneRenderer, vehicles, routes) -> np.ndarray:
    """Where the dynamic layer may draw: around every vehicle and route, and the caption rows."""
    mask = np.zeros(r.shape, np.uint8)
    for xy, length, width in zip(vehicles.position_N2, vehicles.length_N, vehicles.width_N):
        c = r.to_px(xy)
        cv2.circle(mask, (round(c[0]), round(c[1])),
                   int(np.ceil(0.5 * np.hypot(length, width) * r.px_per_m)) + 3, 1, -1)
    for route in routes:
        if len(route) >= 2:
            pts = np.rint(r.to_px(route)).astype(np.int32)
            cv2.polylines(mask, [pts], False, 1, int(np.ceil(0.35 * r.px_per_m)) + 8)
    legend_rows = r.map_height + 4 + 20  # the panel's first text row is the legend, static
    mask[legend_rows:] = 1
    return mask.astype(bool)


def test_static_layer_is_the_whole_road_in_every_frame():
    env, seen = states("left_turn", 25)
    r = SceneRenderer(env.backend.lane_graph, env.backend.mission)
    static = r.static.copy()
    assert not r.static.flags.writeable
    # Every lane is drawn: each centre-line sample (but the two ends, on the lane's edge)
    # lands on road, not background.
    road = np.any(static[: r.map_height] != BACKGROUND, axis=-1)
    for lane in env.backend.lane_graph.lanes.values():
        c = np.rint(r.to_px(lane.centerline_P2[1:-1])).astype(int)
        assert road[c[:, 1], c[:, 0]].all(), f"lane {lane.id} missing from the static layer"
    frames = []
    for vehicles, routes, caption in seen:
        frame = r.frame(vehicles, routes, caption)
        assert np.array_equal(frame, r.frame(vehicles, routes, caption))  # the same state, the same frame
        changed = np.any(frame != static, axis=-1)
        assert changed.any()
        outside = changed & ~dynamic_mask(r, vehicles, routes)
        assert not outside.any(), f"{outside.sum()} pixels off the static layer away from any vehicle or route"
        frames.append(frame)
    assert np.array_equal(r.static, static)  # rendering never writes into the static layer
    # No frame loses the road (the flicker of highway-env's viewer): almost all of it is
    # the static layer's, pixel for pixel, in every frame.
    for frame in frames:
        same = np.all(frame[: r.map_height] == static[: r.map_height], axis=-1)
        assert same[road].mean() > 0.9
    env.close()


def test_junction_areas_come_from_the_lane_graph():
    env = ScenarioEnv(scenario="left_turn")
    found = junction_lanes(env.backend.lane_graph)
    # The T-junction's box: the minor road's turns and the major road's lanes they cross.
    assert {"js>jw2:0", "js>jw2:1", "js>je:0", "jw>je:0", "jw>je:1", "jx>jw2:0", "jx>jw2:1"} == set(found)
    overtake = ScenarioEnv(scenario="overtake")
    assert junction_lanes(overtake.backend.lane_graph) == frozenset()  # two lanes side by side: no junction


def test_episode_video_and_unchanged_episode(tmp_path):
    """Frames of every decision and of the last state; the episode is the same with and
    without rendering (observations bit for bit)."""
    def drive(render: bool):
        env = ScenarioEnv(scenario="overtake", split="test", frame_skip=3)
        video = EpisodeVideo(env, "rdm") if render else None
        seen = []

        def on_step(step):
            seen.append({k: v.copy() for k, v in step.obs.items()})
            if video is not None:
                video.on_step(step)

        res = run_episode(env, make_rule_based("rdm", env), 1, on_step=on_step,
                          on_reset=video.on_reset if video else None)
        env.close()
        return res, seen, video

    res_a, obs_a, video = drive(True)
    res_b, obs_b, _ = drive(False)
    assert (res_a.outcome, res_a.steps) == (res_b.outcome, res_b.steps)
    assert len(obs_a) == len(obs_b) and all(
        np.array_equal(a[k], b[k]) for a, b in zip(obs_a, obs_b) for k in a)
    assert len(video.frames) == len(obs_a) + 1  # every decision, then the last state
    shape = video.renderer.shape
    assert all(f.shape == (*shape, 3) for f in video.frames)
    path = write_video(video.frames, tmp_path / "episode.gif", fps=6.7)
    assert path.suffix == video_extension() and path.stat().st_size > 0
    import imageio.v3 as iio

    back = iio.imread(path, index=None)
    assert back.shape[0] == len(video.frames) and back.shape[1:3] == shape


@pytest.mark.parametrize("scenario", ["roundabout_b"])
def test_render_speed(scenario, tmp_path):
    """Frames per second of the renderer on the largest map, and the time to write a
    400-frame video (printed; no assertion on speed)."""
    env, seen = states(scenario, 30)
    t0 = time.perf_counter()
    r = SceneRenderer(env.backend.lane_graph, env.backend.mission)
    t_static = time.perf_counter() - t0
    frames = []
    t0 = time.perf_counter()
    for i in range(400):
        vehicles, routes, caption = seen[i % len(seen)]
        frames.append(r.frame(vehicles, routes, caption, trail=np.zeros((0, 2))))
    t_frames = time.perf_counter() - t0
    t0 = time.perf_counter()
    path = write_video(frames, tmp_path / "speed", fps=6.7)
    t_video = time.perf_counter() - t0
    n_veh = np.mean([len(v.ids) for v, _, _ in seen])
    print(f"\n{scenario}: {r.shape[1]}x{r.shape[0]} px, {n_veh:.0f} vehicles; static layer {1000 * t_static:.0f} ms; "
          f"400 frames {t_frames:.2f} s ({400 / t_frames:.0f} frames/s); {path.suffix} of 400 frames {t_video:.2f} s")
    assert len(frames) == 400
    env.close()
