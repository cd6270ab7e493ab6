#!/usr/bin/env bash
# The RDM table of docs/experiments/calibration.md on the SMARTS backend: 50 test episodes per paper scenario.
# Writes results/rule_based_smarts/rdm/<scenario>/ (eval.json, episodes.csv). Scenarios may
# be given as arguments (default: all five).
set -euo pipefail
cd "$(dirname "$0")/.."
SCENERE=${SCENEREP:-.venv/bin/scenerep}
scenarios=${*:-left_turn double_merge roundabout_a roundabout_b roundabout_c}
for scenario in $scenarios; do
  out=results/rule_based_smarts/rdm/$scenario
  "$SCENERE" evaluate --agent rdm --backend smarts --scenario "$scenario" --split test --episodes 50 --out "$out" > /dev/null
  rm -rf "$out/trajectories"  # per-step logs stay local
done
"$SCENERE" table results/rule_based_smarts/rdm/*
