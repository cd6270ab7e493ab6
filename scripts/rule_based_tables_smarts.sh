#!/usr/bin/env bash
# The rule-based tables of docs/experiments/calibration.md and smarts-traffic.md on the SMARTS
# backend: 50 test episodes per paper scenario. Writes results/rule_based_smarts/<agent>/<scenario>/
# (eval.json, episodes.csv). AGENTS picks the drivers (default: random rdm careful);
# scenarios may be given as arguments (default: all five). TRAFFIC adds traffic options and OUT
# names the folder, e.g. TRAFFIC="--ego-ignoring pair" OUT=results/rule_based_smarts_ego_pair.
set -euo pipefail
cd "$(dirname "$0")/.."
SCENERE=${SCENEREP:-.venv/bin/scenerep}
scenarios=${*:-left_turn double_merge roundabout_a roundabout_b roundabout_c}
for agent in ${AGENTS:-random rdm careful}; do
  for scenario in $scenarios; do
    out=${OUT:-results/rule_based_smarts}/$agent/$scenario
    "$SCENERE" evaluate --agent "$agent" --backend smarts --scenario "$scenario" --split test --episodes 50 \
      ${TRAFFIC:-} --out "$out" --overwrite > /dev/null
    rm -rf "$out/trajectories"  # per-step logs stay local
  done
done
"$SCENERE" table "${OUT:-results/rule_based_smarts}"/*/*
