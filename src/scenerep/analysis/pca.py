"""`scenerep analyze pca` (the paper's Fig. 11 and Table VI): how separable a SAC-family
agent's Q values are in the PCA plane of the critics' inputs.

Points: the states of N test episodes driven by the run's own (deterministic) policy; for
each state K actions drawn from the policy and K drawn uniformly from [-1, 1]^2; each
(state, action) pair gives a point x = [h, a] (h the encoder latent, a the action; or, with
`features="critic-input"`, [h, mean of the two Q heads' ReLU action embeddings], the vector
the heads' first hidden layers read) and its value q = (Q1 + Q2) / 2.

PCA and separability (docs/guide/analysis.md gives the reasoning where the paper is terse):
the points are centred (not scaled: the critic reads these units) and projected on their
first two principal components; each component is then min-max normalised to [0, 1].
The Q values group into the middle M (25th <= q <= 75th percentile), the top T
(q >= the (100 - e)th percentile) and the bottom B (q <= the e-th percentile), e = 5 by
default. With c_G the centroid of group G in the normalised plane,

    Norm L2 = (||c_T - c_M|| + ||c_B - c_M||) / (2 sqrt 2),

in [0, 1] (sqrt 2 is the diagonal of the unit square); maxQ and minQ are the largest and
smallest q over all points."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenerep.analysis.evals import write_csv, write_markdown
from scenerep.envs.action import ACTION_DIM
from scenerep.envs.episode import StepRecord, run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import PRESETS
from scenerep.runs import RunPolicy, load_agent, read_run_config, run_env_kwargs

FEATURES = ("latent-action", "critic-input")
"""What a point's vector is: [h, a], or [h, mean ReLU action embedding of the two Q heads]."""


@dataclass(frozen=True)
class Separability:
    """The separability of Q values in a normalised PCA plane (see the module docstring)."""

    norm_l2: float
    d_top: float
    """||c_T - c_M||: centroid of the top-Q group to the middle group's."""
    d_bottom: float
    """||c_B - c_M||."""
    max_q: float
    min_q: float
    n_middle: int
    n_top: int
    n_bottom: int


def pca_plane(x_ND: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first two principal components of the rows of `x_ND` (centred, not scaled),
    each min-max normalised to [0, 1] (a constant component maps to 0.5); and the share of
    the variance each explains. Returns (points [N, 2], explained [2])."""
    x = np.asarray(x_ND, dtype=np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"PCA needs at least 2 points [N, D], got shape {x.shape}")
    centred = x - x.mean(0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(2, vt.shape[0])
    proj = centred @ vt[:k].T
    if k < 2:
        proj = np.concatenate([proj, np.zeros((len(proj), 2 - k))], 1)
    var = sv**2
    explained = np.zeros(2)
    explained[:k] = var[:k] / var.sum() if var.sum() > 0 else 0.0
    lo, hi = proj.min(0), proj.max(0)
    span = hi - lo
    plane = np.where(span > 1e-12, (proj - lo) / np.where(span > 1e-12, span, 1.0), 0.5)
    return plane, explained


def separability(plane_N2: np.ndarray, q_N: np.ndarray, extreme: float = 5.0) -> Separability:
    """Norm L2 of Q values `q_N` at points `plane_N2` of the normalised plane: the mean
    distance from the middle group's centroid (25th-75th percentile) to the top and bottom
    groups' (beyond the `extreme` percentiles), divided by sqrt 2."""
    if not 0 < extreme < 25:
        raise ValueError(f"the extreme percentile must be in (0, 25), got {extreme}")
    p = np.asarray(plane_N2, dtype=np.float64)
    q = np.asarray(q_N, dtype=np.float64)
    if p.shape != (len(q), 2) or len(q) == 0:
        raise ValueError(f"expected points [N, 2] and values [N], got {p.shape} and {q.shape}")
    q_lo, q25, q75, q_hi = np.percentile(q, [extreme, 25, 75, 100 - extreme])
    middle, top, bottom = (q >= q25) & (q <= q75), q >= q_hi, q <= q_lo
    c_m, c_t, c_b = (p[g].mean(0) for g in (middle, top, bottom))
    d_top, d_bottom = float(np.linalg.norm(c_t - c_m)), float(np.linalg.norm(c_b - c_m))
    return Separability((d_top + d_bottom) / (2.0 * math.sqrt(2.0)), d_top, d_bottom, float(q.max()),
                        float(q.min()), int(middle.sum()), int(top.sum()), int(bottom.sum()))


def check_sac_run(run: Path) -> str:
    """The agent of a run folder, which must be of the SAC family (critics to read)."""
    _, train, _ = read_run_config(Path(run), f"{run} is not a training run (no config.json)")
    if train.agent not in PRESETS:
        raise ValueError(f"{run}: agent {train.agent!r} has no double-Q critic; the PCA of the critics' inputs is "
                         f"for the SAC family: {', '.join(PRESETS)}")
    return train.agent


def collect_states(env: ScenarioEnv, policy: RunPolicy, episodes: int) -> list[dict[str, np.ndarray]]:
    """The observations of episodes 0..episodes-1 of the env's split, as the policy meets them."""
    states: list[dict[str, np.ndarray]] = []

    def on_step(step: StepRecord) -> None:
        states.append(step.obs)

    for i in range(episodes):
        run_episode(env, policy, i, on_step=on_step)
    return states


def critic_points(agent: Any, states: Sequence[dict[str, np.ndarray]], actions: int, seed: int = 0,
                  features: str = "latent-action", chunk: int = 256) -> dict[str, np.ndarray]:
    """Every state with `actions` policy-sampled and `actions` uniform actions: the point
    vectors x [M, D], the two Q values q [M, 2], and each point's source ("policy" or
    "uniform") and state index."""
    import torch

    if features not in FEATURES:
        raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
    gen = torch.Generator(device=agent.device)
    gen.manual_seed(seed)
    xs, qs, sources, index = [], [], [], []
    keys = agent.obs_keys
    with torch.no_grad():
        for start in range(0, len(states), chunk):
            part = states[start:start + chunk]
            obs = {k: torch.as_tensor(np.stack([s[k] for s in part]), device=agent.device) for k in keys}
            h = agent.encoder(obs).float()
            b = len(part)
            h_rep = h.repeat_interleave(actions, 0)
            a_pol = agent.actor.sample(h_rep, gen)[0].float()
            a_uni = torch.rand((b * actions, ACTION_DIM), generator=gen, device=agent.device) * 2.0 - 1.0
            for name, a in (("policy", a_pol), ("uniform", a_uni)):
                q = agent.critic(h_rep, a)[..., 0].T  # [M, 2]
                if features == "latent-action":
                    x = torch.cat([h_rep, a], 1)
                else:
                    emb = torch.relu(agent.critic.action_embedding(a.expand(2, *a.shape))).mean(0)
                    x = torch.cat([h_rep, emb], 1)
                xs.append(x.cpu().numpy())
                qs.append(q.float().cpu().numpy())
                sources += [name] * len(a)
                index.append(np.repeat(np.arange(start, start + b), actions))
    return {"x": np.concatenate(xs), "q": np.concatenate(qs), "source": np.array(sources),
            "state": np.concatenate(index)}


def analyze_pca(runs: Sequence[Path], scenario: str, episodes: int, out: Path, *, split: str = "test",
                checkpoint: str = "best", actions: int = 8, seed: int = 0, extreme: float = 5.0,
                features: str = "latent-action", labels: Sequence[str] | None = None,
                device: str = "auto") -> list[Path]:
    """Fig. 11 and Table VI for every run: pca.png, separability.csv / .md and pca_points.csv in `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if labels and len(labels) != len(runs):
        raise ValueError(f"--label is given {len(labels)} times for {len(runs)} runs: once per run, in order")
    if episodes < 1 or actions < 1:
        raise ValueError(f"--episodes and --actions must be >= 1, got {episodes} and {actions}")
    if features not in FEATURES:
        raise ValueError(f"unknown --features {features!r}; valid: {', '.join(FEATURES)}")
    names = [check_sac_run(Path(r)) for r in runs]  # every run checked before any is simulated
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for i, run in enumerate(runs):
        agent, config = load_agent(Path(run), checkpoint, device)
        for module in (agent.encoder, agent.critic, agent.actor):
            module.eval()
        env = ScenarioEnv(scenario=scenario, split=split, backend=config["env"]["backend"], **run_env_kwargs(config))
        try:
            states = collect_states(env, RunPolicy(agent), episodes)
        finally:
            env.close()
        pts = critic_points(agent, states, actions, seed, features)
        q_mean = pts["q"].mean(1)
        plane, explained = pca_plane(pts["x"])
        label = labels[i] if labels else f"{names[i]} ({Path(run).name})"
        results.append((label, names[i], Path(run), len(states), pts, q_mean, plane, explained))

    fig, axes = plt.subplots(1, len(results), figsize=(4.6 * len(results), 4.4), squeeze=False, layout="constrained")
    rows: list[dict[str, object]] = []
    point_rows: list[dict[str, object]] = []
    for ax, (label, agent_name, run, n_states, pts, q_mean, plane, explained) in zip(axes[0], results):
        sep = {"all": separability(plane, q_mean, extreme)}
        for source in ("policy", "uniform"):
            sel = pts["source"] == source
            sep[source] = separability(plane[sel], q_mean[sel], extreme)
        order = np.argsort(q_mean)  # high Q drawn last, on top
        sc = ax.scatter(plane[order, 0], plane[order, 1], c=q_mean[order], s=4, cmap="viridis", linewidths=0)
        fig.colorbar(sc, ax=ax, label="mean Q of the two critics")
        ax.set_title(f"{label}\nNorm L2 {sep['all'].norm_l2:.3f}", fontsize=9)
        ax.set_xlabel(f"PC1 ({100 * explained[0]:.0f} % var., normalised)")
        ax.set_ylabel(f"PC2 ({100 * explained[1]:.0f} % var., normalised)")
        ax.set_xlim(-0.03, 1.03)
        ax.set_ylim(-0.03, 1.03)
        ax.set_aspect("equal")
        for source, s in sep.items():
            n_points = len(q_mean) if source == "all" else int((pts["source"] == source).sum())
            rows.append({"method": label, "agent": agent_name, "run": str(run), "scenario": scenario,
                         "actions": source, "states": n_states, "points": n_points, "norm_l2": s.norm_l2, "max_q": s.max_q, "min_q": s.min_q, "d_top": s.d_top,
                         "d_bottom": s.d_bottom, "n_middle": s.n_middle, "n_top": s.n_top, "n_bottom": s.n_bottom,
                         "pc1_var": float(explained[0]), "pc2_var": float(explained[1])})
        for j in range(len(q_mean)):
            point_rows.append({"method": label, "state": int(pts["state"][j]), "actions": str(pts["source"][j]),
                               "pc1": round(float(plane[j, 0]), 5), "pc2": round(float(plane[j, 1]), 5),
                               "q1": float(pts["q"][j, 0]), "q2": float(pts["q"][j, 1]), "q_mean": float(q_mean[j])})
    fig.suptitle(f"PCA of the critics' inputs [{'h, a' if features == 'latent-action' else 'h, emb(a)'}], {scenario}\n"
                 f"{split}: {episodes} episodes, {actions} policy + {actions} uniform actions per state", fontsize=9)
    png = out / "pca.png"
    fig.savefig(png, dpi=130)
    plt.close(fig)
    write_csv(rows, out / "separability.csv")
    table = [{"Methods": r["method"], "Scenario": r["scenario"], "Norm L2": r["norm_l2"], "maxQ": r["max_q"],
              "minQ": r["min_q"]} for r in rows if r["actions"] == "all"]
    write_markdown(table, out / "separability.md",
                   f"Table VI: separability of the Q values in the PCA plane (policy and uniform actions together; "
                   f"extreme groups beyond the {extreme:g}th percentiles; see docs/guide/analysis.md)")
    write_csv(point_rows, out / "pca_points.csv")
    return [png, out / "separability.csv", out / "separability.md", out / "pca_points.csv"]
