#!/usr/bin/env bash
# Calibration sweep on the train split: rdm and careful (5 and 12 observed neighbours) on
# one scenario at several flow scales. Prints one line per run; files in $OUT.
#   bash scripts/calibration_sweep.sh left_turn 20 "1.0 1.3 1.6"
# DRIVERS replaces driver-distribution ranges (scenerep evaluate --drivers), TAG names the variant:
#   TAG=ignore1 DRIVERS="ignore_foe_prob=1,1" bash scripts/calibration_sweep.sh left_turn 20 1.0
set -euo pipefail
cd "$(dirname "$0")/.."
SCENEREP=${SCENEREP:-.venv/bin/scenerep}
scenario=${1:-left_turn}; episodes=${2:-20}; scales=${3:-1.0 1.3 1.6}
OUT=${OUT:-runs/calibration}
drivers=()
for d in ${DRIVERS:-}; do drivers+=(--drivers "$d"); done
for f in $scales; do
  for who in "rdm 5" "careful 5" "careful 12"; do
    read -r agent n <<< "$who"
    out=$OUT/$scenario/${agent}_n${n}_f$f${TAG:+_$TAG}
    "$SCENEREP" evaluate --agent "$agent" --scenario "$scenario" --split train --episodes "$episodes" \
      --flow-scale "$f" --n-neighbours "$n" "${drivers[@]}" --out "$out" > /dev/null 2>&1
    rm -rf "$out/trajectories"
    python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[2], 'flow', sys.argv[3], 'n', sys.argv[4],
      'success %.0f collision %.0f stagnation %.0f' % tuple(100 * d[k] for k in ('success_rate', 'collision_rate', 'stagnation_rate')))" \
      "$out/eval.json" "$agent" "$f" "$n"
  done
done
