#!/bin/sh
# Put the committed runs of results/robustness into runs/defence, with the policies that other
# folders of results/ keep, so that `make defence` evaluates only what they lack (nothing).
set -e
mkdir -p runs/defence/trials
cp -r results/robustness/trials/. runs/defence/trials/
for s in 0 1 2; do
  cp results/trials/mappo_s$s/policy.msgpack runs/defence/trials/mappo_s$s/
  cp results/trials/ca-mappo_k5_vs-either-straight_s$s/policy.msgpack \
     runs/defence/trials/ca-mappo_k5_vs-either-straight_s$s/
  cp results/paper/trials/ca-mappo_k5_s$s/policy.msgpack runs/defence/trials/paper_s$s/
done
