"""Calibration probe: the careful driver with other margins, on the train split.

Sets class attributes of `GapAcceptanceDriver` for this process only (the code's defaults
are unchanged) and prints success / collision / timeout % over the first EPISODES train
episodes, e.g. the narrower margins of docs/experiments/calibration.md at 1.6x flows with 12 neighbours:

    .venv/bin/python scripts/careful_margin_probe.py left_turn 1.6 12 20 \\
        "SPEED_MULTS=(0.9,1.0,1.1)" "SPEED_CLEARANCE=0.15"
"""

from __future__ import annotations

import ast
import collections
import sys

from scenerep.agents.rule_based import GapAcceptanceDriver
from scenerep.envs.episode import run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import make_rule_based


def main(argv: list[str]) -> None:
    scenario, flow, n, episodes = argv[0], float(argv[1]), int(argv[2]), int(argv[3])
    for setting in argv[4:]:
        name, value = setting.split("=", 1)
        if not hasattr(GapAcceptanceDriver, name):
            raise SystemExit(f"GapAcceptanceDriver has no setting {name!r}")
        setattr(GapAcceptanceDriver, name, ast.literal_eval(value))
    env = ScenarioEnv(scenario=scenario, split="train", backend_kwargs={"flow_scale": flow},
                      state={"n_neighbours": n})
    driver = make_rule_based("careful", env)
    outcomes = collections.Counter(run_episode(env, driver, episode, None).outcome for episode in range(episodes))
    print(scenario, flow, n, argv[4:], {k: round(100 * v / episodes) for k, v in outcomes.items()})


if __name__ == "__main__":
    main(sys.argv[1:])
