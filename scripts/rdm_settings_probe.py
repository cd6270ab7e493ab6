"""Calibration probe: the RDM with other driver settings, on the train split.

Replaces fields of the RDM's `DriverSettings` for this process only (the code's defaults
are unchanged) and prints outcome % over the first EPISODES train episodes, e.g. the
traffic's mean driver's junction look-ahead (3 s x (1 - 0.6 x 0.5), junction impatience at
its Table I mean):

    .venv/bin/python scripts/rdm_settings_probe.py left_turn 20 conflict_horizon=2.1
"""

from __future__ import annotations

import collections
import dataclasses
import sys

from scenerep.agents.rule_based import RDM, RuleBasedDriver
from scenerep.envs.episode import run_episode
from scenerep.envs.scenario_env import ScenarioEnv


def main(argv: list[str]) -> None:
    scenario, episodes = argv[0], int(argv[1])
    valid = {f.name for f in dataclasses.fields(RDM)}
    changes = {}
    for setting in argv[2:]:
        name, _, value = setting.partition("=")
        if name not in valid:
            raise SystemExit(f"the RDM has no setting {name!r}; valid: {', '.join(sorted(valid))}")
        changes[name] = type(getattr(RDM, name))(value) if not isinstance(getattr(RDM, name), bool) else value == "True"
    env = ScenarioEnv(scenario=scenario, split="train")
    driver = RuleBasedDriver(env.backend.lane_graph, env.backend.mission, dataclasses.replace(RDM, **changes))
    outcomes = collections.Counter(run_episode(env, driver, episode, None).outcome for episode in range(episodes))
    env.close()
    print(scenario, changes, {k: round(100 * v / episodes) for k, v in sorted(outcomes.items())})


if __name__ == "__main__":
    main(sys.argv[1:])
