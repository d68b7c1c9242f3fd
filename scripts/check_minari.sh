#!/usr/bin/env bash
# `make check-minari`: a demo-like store (generated Lift PH + MH + MG, relabelled, quality) and an image store (the
# PH and MH files with two synthetic 84x84 cameras), each exported with `dtdata export --format minari` and read back
# with Minari's own loader, its sampling and filtering, and d3rlpy (scripts/check_minari.py, in the Minari venv).
set -euo pipefail
CHECK=${CHECK:-check-minari-out}
DT=${DT:-.venv/bin/dtdata}
PY=${PY:-.venv/bin/python}
MPY=${MPY:-.venv-minari/bin/python}
rm -rf "$CHECK"
mkdir -p "$CHECK"
export MINARI_DATASETS_PATH="$PWD/$CHECK/minari"
echo "== a demo-like store: generated Lift PH + MH + MG, relabelled, with quality columns"
$DT generate "$CHECK/data" --task lift --seed 0 --ph 6 --mh 12 --mg 12 --workers 2
$DT convert "$CHECK/data/lift_ph.hdf5" "$CHECK/data/lift_mh.hdf5" "$CHECK/data/lift_mg.hdf5" --out "$CHECK/store" >/dev/null
$DT relabel "$CHECK/store" --workers 2 >/dev/null
$DT quality "$CHECK/store" >/dev/null
$DT export "$CHECK/store" --format minari --reward semi-sparse   # -> $MINARI_DATASETS_PATH/dtdata/lift/semi-sparse-v0
$MPY scripts/check_minari.py "$CHECK/store" dtdata/lift/semi-sparse-v0 --reward semi-sparse --percentile 50 --steps 50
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
$DT export "$CHECK/image-store" --format minari --reward dense --dataset-id dtdata/lift/image-dense-v0
$MPY scripts/check_minari.py "$CHECK/image-store" dtdata/lift/image-dense-v0 --reward dense --percentile 50 --steps 0
