#!/usr/bin/env bash
# The rule-based calibration tables of the README: rdm and careful, 50 test episodes on
# each paper scenario (highway backend). Writes results/rule_based/<agent>/<scenario>/.
# AGENTS="rdm" (or "careful") runs one agent, e.g. two such runs side by side on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
SCENERE=${SCENEREP:-.venv/bin/scenerep}
for agent in ${AGENTS:-rdm careful}; do
  for scenario in left_turn double_merge roundabout_a roundabout_b roundabout_c; do
    out=results/rule_based/$agent/$scenario
    "$SCENERE" evaluate --agent "$agent" --scenario "$scenario" --split test --episodes 50 --out "$out" > /dev/null
    rm -rf "$out/trajectories"  # per-step logs stay local; eval.json and episodes.csv are kept
  done
done
"$SCENERE" table results/rule_based/*/*
