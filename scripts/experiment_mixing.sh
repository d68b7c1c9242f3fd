#!/usr/bin/env bash
# Mixing at a demonstration ratio (R2D3's ρ) on generated Lift-All or Can-All: naive BC trained on the
# demonstrations plus the successful rollouts of a first policy, at 25% and 50% of every batch, 3 training seeds
# each, against naive BC on the demonstrations alone (RESULTS.md's row, same budget and evaluation episodes).
#
# The first policy is a RESULTS.md row's training seed 0 (FIRST, default DT-20 (GMM): dt20), played on env seeds
# 300000-300049: episodes no evaluation of the table uses, so the mixed-in rollouts never start where the
# policies are evaluated.
#
#   REPRODUCE_OUT=reproduce-out bash scripts/experiment_mixing.sh   # after `make reproduce` made Lift's runs
#   TASK=can FIRST=dt3 REPRODUCE_OUT=reproduce-out bash scripts/experiment_mixing.sh
set -euo pipefail
OUT=${REPRODUCE_OUT:-reproduce-out}
DT=${DT:-.venv/bin/dtdata}
TASK=${TASK:-lift}  # can, once `python scripts/reproduce.py --tasks can` has made its store and runs
FIRST=${FIRST:-dt20}  # the row key (RUN_ORDER in scripts/reproduce.py) whose seed 0 plays the rollouts
STORE=$OUT/$TASK/store
WORK=$OUT/$TASK/mixing
# the BC row's own budget and evaluation options: what its command had after `--seed N`
read -r -a BUDGET < <(python3 -c 'import json, sys; c = json.load(open(sys.argv[1]))["command"]
print(" ".join(c[c.index("--seed") + 2:]))' "$OUT/$TASK/runs/bc/seed0/reproduce.json")
mkdir -p "$WORK"
# the first policy's rollouts are remade when FIRST changes (a folder without its row file was dt20's)
if [ ! -f "$WORK/first/rollouts/manifest.json" ] || [ "$(cat "$WORK/first/row" 2>/dev/null || echo dt20)" != "$FIRST" ]; then
  rm -rf "$WORK/first" "$WORK"/bc-mix*
  mkdir -p "$WORK/first"
  cp "$OUT/$TASK/runs/$FIRST/seed0/"{checkpoint.pt,run.json,metrics.parquet} "$WORK/first/"
  "$DT" evaluate "$WORK/first" --episodes 50 --seed 300000 --workers 2
  echo "$FIRST" > "$WORK/first/row"
fi
for ratio in 0.25 0.5; do
  demos=$(python3 -c "print(round(1 - $ratio, 2))")
  for seed in 0 1 2; do
    run=$WORK/bc-mix$ratio/seed$seed
    [ -f "$run/eval.json" ] && continue
    rm -rf "$run"
    "$DT" train "$STORE" --model bc --mix "demos:$demos,$WORK/first#success:$ratio" --seed "$seed" \
      "${BUDGET[@]}" --out "$run"
  done
done
"$DT" compare "$OUT/$TASK/runs/bc/seed"{0,1,2} "$WORK/bc-mix0.25/seed"{0,1,2}
"$DT" compare "$OUT/$TASK/runs/bc/seed"{0,1,2} "$WORK/bc-mix0.5/seed"{0,1,2}
