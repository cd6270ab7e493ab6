"""What a SAC run's critic thinks of driving on, against stopping, along RDM's episodes.

RDM drives episodes of the run's scenario (its env settings). At each decision the run's
critic (the min of its two heads, as the actor sees it) scores three actions on the same
state: RDM's own, stopping (target speed 0, keep the lane) and the actor's deterministic
action. If stopping scores above RDM's action, a policy that follows the critic learns to
wait, whatever successes the buffer holds (docs/experiments/double-merge.md, Q5).

    python scripts/probe_critic.py RUN [--checkpoint best last] [--split test] [--episodes 10]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from scenerep.agents.rule_based import map_driver
from scenerep.envs.action import encode_action
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.runs import load_agent, run_env_kwargs


def q_values(agent, obs: dict[str, np.ndarray], actions_A2: np.ndarray) -> np.ndarray:
    """min(Q1, Q2) of each action on one observation."""
    obs_t = {k: torch.as_tensor(np.asarray(obs[k])).unsqueeze(0) for k in agent.obs_keys}
    with torch.no_grad():
        h_1D = agent.encoder(obs_t)
        h_AD = h_1D.expand(len(actions_A2), -1)
        q_2A1 = agent.critic(h_AD, torch.as_tensor(actions_A2, dtype=torch.float32))
    return q_2A1.min(0).values[:, 0].numpy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run")
    p.add_argument("--checkpoint", nargs="+", default=["best", "last"])
    p.add_argument("--split", default="test")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", help="JSON file for the per-decision values")
    args = p.parse_args()
    torch.set_num_threads(1)
    agents = {}
    for which in args.checkpoint:
        agents[which], config = load_agent(args.run, which, "cpu")
    env = ScenarioEnv(scenario=config["env"]["scenario"], split=args.split, backend=config["env"]["backend"],
                      **run_env_kwargs(config))
    stop = encode_action(0.0, 0)
    rows = []
    try:
        for ep in range(args.episodes):
            obs, info = env.reset(seed=ep)
            driver = map_driver("rdm", *env.scene_map())
            step, done = 0, False
            while not done:
                a_rdm = driver.act(obs, info)
                row = {"episode": ep, "step": step}
                for which, agent in agents.items():
                    a_pi = agent.act(obs, deterministic=True)
                    q = q_values(agent, obs, np.stack([a_rdm, stop, a_pi]))
                    row[which] = {"rdm": float(q[0]), "stop": float(q[1]), "policy": float(q[2])}
                rows.append(row)
                obs, _, term, trunc, info = env.step(a_rdm)
                done, step = term or trunc, step + 1
            rows[-1]["outcome"] = info["outcome"]
    finally:
        env.close()
    outcomes = [r["outcome"] for r in rows if "outcome" in r]
    print(f"{args.run}: RDM on {args.episodes} {args.split} episodes ({outcomes.count('success')} successes), "
          f"{len(rows)} decisions; mean min-Q of each action")
    print("| checkpoint | decisions | Q(rdm) | Q(stop) | Q(policy) | share with Q(stop) > Q(rdm) |")
    print("|---|---|---|---|---|---|")
    for which in agents:
        for name, sel in (("first", [r for r in rows if r["step"] == 0]), ("all", rows)):
            q = np.array([[r[which]["rdm"], r[which]["stop"], r[which]["policy"]] for r in sel])
            print(f"| {which} | {name} ({len(sel)}) | {q[:, 0].mean():+.3f} | {q[:, 1].mean():+.3f} | "
                  f"{q[:, 2].mean():+.3f} | {(q[:, 1] > q[:, 0]).mean():.2f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f)


if __name__ == "__main__":
    main()
