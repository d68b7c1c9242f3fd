#!/usr/bin/env bash
# `make check-viewer`: `dtdata inspect STORE --serve` on a small generated, relabelled store, opened in Debian's
# Chromium (not headless: its virtual time stops before the viewer loads) under Xvfb; screenshots until the page
# shows the recording (scripts/check_viewer.py), and once more of rerun's welcome page (no recording), which must
# not pass the same test. Needs chromium and xvfb (`apt-get install chromium xvfb`).
set -euo pipefail
CHECK=${CHECK:-check-viewer-out}
DT=${DT:-.venv/bin/dtdata}
PY=${PY:-.venv/bin/python}
DISPLAY_NUM=${DISPLAY_NUM:-:97}
PORT=${PORT:-9097}
for bin in chromium Xvfb; do
  command -v $bin >/dev/null || { echo "error: $bin not found (apt-get install chromium xvfb)"; exit 1; }
done
rm -rf "$CHECK"
mkdir -p "$CHECK"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
echo "== a small store: generated Lift PH + MH + MG, relabelled, with quality columns"
$DT generate "$CHECK/data" --task lift --seed 0 --ph 2 --mh 6 --mg 3 --workers 2 >/dev/null
$DT convert "$CHECK/data/lift_ph.hdf5" "$CHECK/data/lift_mh.hdf5" "$CHECK/data/lift_mg.hdf5" --out "$CHECK/store" >/dev/null
$DT relabel "$CHECK/store" --workers 2 >/dev/null
$DT quality "$CHECK/store" >/dev/null
Xvfb "$DISPLAY_NUM" -screen 0 1600x1000x24 -nolisten tcp >"$CHECK/xvfb.log" 2>&1 &
pids+=($!)
$DT inspect "$CHECK/store" --serve --port "$PORT" >"$CHECK/serve.log" 2>&1 &
pids+=($!)
for _ in $(seq 60); do grep -q "serving at" "$CHECK/serve.log" && break; sleep 2; done
URL=$(grep -o "http://localhost:$PORT[^ ]*" "$CHECK/serve.log" | head -1)
[ -n "$URL" ] || { echo "error: dtdata inspect --serve printed no URL"; cat "$CHECK/serve.log"; exit 1; }
echo "== $URL in Chromium under Xvfb $DISPLAY_NUM"
browse() {  # URL PROFILE
  DISPLAY="$DISPLAY_NUM" chromium --no-sandbox --no-first-run --no-default-browser-check --use-angle=swiftshader --enable-unsafe-swiftshader \
    --user-data-dir="$CHECK/$2" --window-position=0,0 --window-size=1600,1000 --app="$1" >"$CHECK/$2.log" 2>&1 &
  pids+=($!)
}
browse "$URL" chromium
$PY scripts/check_viewer.py --display "$DISPLAY_NUM" --out "$CHECK/viewer.png" --timeout 360
kill "${pids[-1]}" 2>/dev/null || true
echo "== rerun's welcome page (the viewer with no recording) must not pass"
browse "http://localhost:$PORT/" welcome
if $PY scripts/check_viewer.py --display "$DISPLAY_NUM" --out "$CHECK/welcome.png" --timeout 60 >"$CHECK/welcome.txt"; then
  cat "$CHECK/welcome.txt"; echo "FAILED: the welcome page passes the test"; exit 1
fi
tail -1 "$CHECK/welcome.txt"
echo "OK: the viewer shows the recording ($CHECK/viewer.png); the welcome page does not pass ($CHECK/welcome.png)"
