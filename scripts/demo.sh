#!/usr/bin/env bash
# The main job on the embedded default data. Each stage is a plain dtdata command a user could type.
set -euo pipefail
DEMO=${DEMO:-demo-out}
export DT=${DT:-.venv/bin/dtdata}
export DEMO
mkdir -p "$DEMO"
echo "== generate: scripted robosuite demos of three skill tiers in the robomimic layout"
$DT generate "$DEMO/data" --task lift --seed 0 --workers 2
echo "== convert: PH + MH + MG (Lift 'All') into one Parquet store"
rm -rf "$DEMO/store" "$DEMO/runs"
$DT convert "$DEMO/data/lift_ph.hdf5" "$DEMO/data/lift_mh.hdf5" "$DEMO/data/lift_mg.hdf5" --out "$DEMO/store"
$DT info "$DEMO/store"
echo "== relabel: dense, sparse and semi-sparse rewards by replaying the recorded states"
$DT relabel "$DEMO/store" --workers 2
echo "== quality: which reward ranks the tiers as they were generated?"
$DT quality "$DEMO/store"
bash scripts/demo_train.sh
echo "== inspect: episodes and the DT's rollouts in rerun"
$DT inspect "$DEMO/store" --save "$DEMO/inspect.rrd"
$DT inspect "$DEMO/runs/dt" --save "$DEMO/dt-run.rrd"
