#!/usr/bin/env bash
# The training part of the demo: naive BC, %BC and DT trained on generated Lift "All" (PH + MH + MG), each
# evaluated in robosuite, then their results side by side. Each stage is a plain dtdata command.
# Expects $DEMO/data/lift_{ph,mh,mg}.hdf5 (dtdata generate); converts into $DEMO/store unless it is there.
set -euo pipefail
DEMO=${DEMO:-demo-out}
DT=${DT:-.venv/bin/dtdata}
WORKERS=${WORKERS:-2}
EPISODES=${EPISODES:-50}
DATA=("$DEMO/data/lift_ph.hdf5" "$DEMO/data/lift_mh.hdf5" "$DEMO/data/lift_mg.hdf5")
# Training length: reproduce's rule, 10 epochs of each run's training steps within 1,500 and 4,000 gradient steps
# (STEPS=N trains every run N steps instead).
if [[ -n "${STEPS:-}" ]]; then LENGTH=(--steps "$STEPS"); else LENGTH=(--epochs 10 --min-steps 1500 --max-steps 4000); fi
COMMON=(--store "$DEMO/store" --eval-episodes "$EPISODES" --workers "$WORKERS" "${LENGTH[@]}")

echo "== train naive BC on All (state only, K = 1): convert, relabel and quality run here once"
$DT train "${DATA[@]}" --model bc "${COMMON[@]}" --out "$DEMO/runs/bc"
echo "== train %BC: BC on the top 10% of episodes by semi-sparse return"
$DT train "${DATA[@]}" --model bc --top 10% "${COMMON[@]}" --out "$DEMO/runs/pbc"
echo "== train DT on All (K = 20, GMM head), conditioned on the p95 training return"
$DT train "${DATA[@]}" --model dt --context 20 "${COMMON[@]}" --out "$DEMO/runs/dt"
echo "== results"
$DT compare "$DEMO/runs/bc" "$DEMO/runs/pbc" "$DEMO/runs/dt"
