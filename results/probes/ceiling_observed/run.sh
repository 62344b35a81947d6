#!/bin/sh
# the information ceiling, attack-second at K = 5, 100 episodes each
for spec in "gaussian 1" "gaussian 10" "correlated 1" "correlated 10" "bias 10"; do
  set -- $spec
  .venv/bin/camappo plan --episodes 100 --chunk 50 --plans 64 --horizon 8 --observed attack-second \
    --window $2 --set attack_kind=$1 --set attack_k=5 --json runs/ceiling/$1_w$2.json > runs/ceiling/$1_w$2.txt 2>&1
done
