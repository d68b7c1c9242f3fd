#!/usr/bin/env bash
# `make check-lerobot`: a demo-like store (generated Lift PH + MH + MG, relabelled, quality), an image store
# (the PH and MH files with two synthetic cameras) and a video store (the PH file with two cameras rendered by
# `dtdata obs`, exported with --video), each exported with `dtdata export --format lerobot` and read back with
# LeRobot's own loader (scripts/check_lerobot.py, in the LeRobot venv).
set -euo pipefail
CHECK=${CHECK:-check-lerobot-out}
DT=${DT:-.venv/bin/dtdata}
PY=${PY:-.venv/bin/python}
LRPY=${LRPY:-.venv-lerobot/bin/python}
# SVT-AV1 prints its configuration for every encoder it opens (LeRobot's delete_episodes re-encodes): errors only
export SVT_LOG=${SVT_LOG:-1}
rm -rf "$CHECK"
mkdir -p "$CHECK"
echo "== a demo-like store: generated Lift PH + MH + MG, relabelled, with quality columns"
$DT generate "$CHECK/data" --task lift --seed 0 --ph 6 --mh 12 --mg 12 --workers 2
$DT convert "$CHECK/data/lift_ph.hdf5" "$CHECK/data/lift_mh.hdf5" "$CHECK/data/lift_mg.hdf5" --out "$CHECK/store" >/dev/null
$DT relabel "$CHECK/store" --workers 2 >/dev/null
$DT quality "$CHECK/store" >/dev/null
$DT export "$CHECK/store" --format lerobot --out "$CHECK/lerobot" --reward semi-sparse --task-text "lift the cube"
$LRPY scripts/check_lerobot.py "$CHECK/store" "$CHECK/lerobot" --reward semi-sparse --percentile 50
echo "== an image store: the PH and MH files with two 84x84 cameras"
PYTHONPATH=. $PY -c "
from pathlib import Path
from tests.factories import add_cameras
for s in ('ph', 'mh'):
    add_cameras(Path('$CHECK/data/lift_' + s + '.hdf5'), Path('$CHECK/lift_' + s + '_image.hdf5'))
"
$DT convert "$CHECK/lift_ph_image.hdf5" "$CHECK/lift_mh_image.hdf5" --out "$CHECK/image-store" >/dev/null
$DT relabel "$CHECK/image-store" --workers 2 >/dev/null
$DT quality "$CHECK/image-store" >/dev/null
$DT export "$CHECK/image-store" --format lerobot --out "$CHECK/image-lerobot" --reward dense
$LRPY scripts/check_lerobot.py "$CHECK/image-store" "$CHECK/image-lerobot" --reward dense --percentile 50
echo "== a video store: the PH file with two 84x84 cameras rendered by dtdata obs, exported with --video"
$DT convert "$CHECK/data/lift_ph.hdf5" --out "$CHECK/video-store" >/dev/null
$DT obs "$CHECK/video-store" --keys none --cameras agentview,robot0_eye_in_hand --workers 2 >/dev/null
t0=$(date +%s%N)
$DT export "$CHECK/video-store" --format lerobot --out "$CHECK/video-lerobot" --video
t1=$(date +%s%N)
$DT export "$CHECK/video-store" --format lerobot --out "$CHECK/video-as-images" >/dev/null
t2=$(date +%s%N)
echo "export --video $(( (t1 - t0) / 1000000 )) ms, as images $(( (t2 - t1) / 1000000 )) ms (each with the CLI's start); bytes:"
(cd "$CHECK" && du -b video-lerobot/videos/*/chunk-000/file-000.mp4 video-lerobot/data/chunk-000/file-000.parquet \
  video-as-images/data/chunk-000/file-000.parquet)
$LRPY scripts/check_lerobot.py "$CHECK/video-store" "$CHECK/video-lerobot"
