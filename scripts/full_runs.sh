#!/usr/bin/env bash
# The 100k-step runs of docs/experiments/ (left-turn.md, roundabout-a.md), one after another, each resumed if its folder already holds
# a checkpoint (so the queue can be restarted after any interruption):
#   RUNS=/data/runs bash scripts/full_runs.sh "scenerep left_turn" "mst left_turn" "ppo left_turn"
# Each job is "AGENT SCENARIO [SEED]"; runs go to $RUNS/SCENARIO/AGENT[_TAG]_fs3_sSEED, logs next
# to them (TAG names a variant, e.g. TAG=alpha0.1 TRAIN_ARGS="--init-alpha 0.1").
# Frame skip 3 (the authors' code; see docs/experiments/left-turn.md), everything else the agent's defaults;
# TRAIN_ARGS adds options to a new run (e.g. TRAIN_ARGS="--junctions straight", the traffic
# of the left-turn runs in docs/experiments/left-turn.md); a resumed run keeps its own.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs/full}
SCENEREP=${SCENEREP:-.venv/bin/scenerep}
for job in "$@"; do
  read -r agent scenario seed <<< "$job"
  seed=${seed:-0}
  out=$RUNS/$scenario/${agent}${TAG:+_$TAG}_fs3_s$seed
  mkdir -p "$RUNS/$scenario"
  if [ -e "$out/checkpoints/last" ] || [ -e "$out/checkpoints/last.old" ]; then
    "$SCENEREP" train --out "$out" --resume >> "$out.log" 2>&1
  else
    "$SCENEREP" train --agent "$agent" --scenario "$scenario" --seed "$seed" --frame-skip 3 \
      --steps 100000 ${TRAIN_ARGS:-} --out "$out" >> "$out.log" 2>&1
  fi
  "$SCENEREP" evaluate --run "$out" --split test --episodes 50 --out "$out/eval_test_best" >> "$out.log" 2>&1
done
