#!/usr/bin/env bash
# The main job on the embedded default data. Each stage is a plain dtdata command a user could type.
set -euo pipefail
DEMO=${DEMO:-demo-out}
DT=.venv/bin/dtdata
mkdir -p "$DEMO"
echo "== generate: scripted robosuite demos in the robomimic layout"
$DT generate "$DEMO/data" --task lift --seed 0
echo "== convert: PH + MH + MG into one Parquet store"
rm -rf "$DEMO/store"
$DT convert "$DEMO/data/lift_ph.hdf5" "$DEMO/data/lift_mh.hdf5" "$DEMO/data/lift_mg.hdf5" --out "$DEMO/store"
echo "== info"
$DT info "$DEMO/store"
