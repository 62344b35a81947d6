#!/usr/bin/env bash
# Train and evaluate what results/ holds: MAPPO and MAACKTR (no noise) and CA-MAPPO at
# K_target = 5, three seeds each, evaluated at K = 5 in the three test scenarios (100 episodes).
# Rerunning skips finished runs and resumes interrupted ones from their checkpoints.
#   scripts/results.sh            (about an hour on 2 CPU cores)
set -euo pipefail
CAMAPPO=${CAMAPPO:-.venv/bin/camappo}
RUNS=${RUNS:-runs/results}
OUT=${OUT:-results}
SEEDS=${SEEDS:-0 1 2}

train() {
  local name=$1; shift
  local dir=$RUNS/$name
  if [ -f "$dir/policy.msgpack" ]; then echo "$name: finished, skipped"; return; fi
  if [ -f "$dir/checkpoints/latest.msgpack" ]; then
    "$CAMAPPO" train "$@" --out "$dir" --resume
  else
    "$CAMAPPO" train "$@" --out "$dir"
  fi
}

for s in $SEEDS; do
  train "mappo_s$s" --algo mappo --seed "$s"
  train "ca-mappo_k5_s$s" --algo ca-mappo --k-target 5 --seed "$s"
  train "maacktr_s$s" --algo maacktr --seed "$s"
done
"$CAMAPPO" summarize "$RUNS"/* --k 5 --episodes 100 --out "$OUT"
