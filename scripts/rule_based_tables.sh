#!/usr/bin/env bash
# The rule-based calibration tables of docs/experiments/calibration.md: rdm and careful, 50 test episodes on
# each paper scenario (highway backend). Writes $OUT/<agent>/<scenario>/ (default
# results/rule_based). AGENTS="rdm" (or "careful") runs one agent, e.g. two such runs side
# by side on 2 cores; SCENARIOS picks scenarios; ARGS passes traffic options to evaluate:
#   OUT=results/rule_based_platoons ARGS="--arrivals platoons:30:0.7" bash scripts/rule_based_tables.sh
set -euo pipefail
cd "$(dirname "$0")/.."
SCENERE=${SCENEREP:-.venv/bin/scenerep}
OUT=${OUT:-results/rule_based}
read -r -a extra <<< "${ARGS:-}"
for agent in ${AGENTS:-rdm careful}; do
  for scenario in ${SCENARIOS:-left_turn double_merge roundabout_a roundabout_b roundabout_c}; do
    out=$OUT/$agent/$scenario
    "$SCENERE" evaluate --agent "$agent" --scenario "$scenario" --split test --episodes 50 "${extra[@]}" \
      --out "$out" > /dev/null
    rm -rf "$out/trajectories"  # per-step logs stay local; eval.json and episodes.csv are kept
  done
done
"$SCENERE" table "$OUT"/*/*
