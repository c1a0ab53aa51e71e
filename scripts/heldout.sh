#!/usr/bin/env bash
# Every given checkpoint on the held-out towns, in-process, query by query
# (docs/experiments/2026-12-15-six-heldout-towns-and-the-gfm.md): renders any missing town, scores each checkpoint with `python -m model.evaluate --hits`, and writes the
# paired comparison against REFERENCE to OUT/heldout-paired.md. The HTTP tables are scripts/results.sh's job; this
# is the cheap way to put many models side by side on more queries than two towns hold.
#   usage: scripts/heldout.sh OUT_DIR CHECKPOINT.pt... ; env TOWNS ("3001 3002 3003 3004 3005 3006"),
#          REFERENCE (checkpoint stem, default prfusion++), THREADS (1)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { sed -n 2,7p "$0"; exit 2; }
OUT=$1
shift
TOWNS=${TOWNS:-"3001 3002 3003 3004 3005 3006"}
REFERENCE=${REFERENCE:-prfusion++}
PY=${PY:-.venv/bin/python}
datasets=()
for seed in $TOWNS; do
  [ -f "$OUT/town-$seed/manifest.json" ] || $PY prfusion_cli.py synth --seed "$seed" --out "$OUT/town-$seed" --frames 120 --quiet
  datasets+=("$OUT/town-$seed")
done
rm -rf "$OUT/heldout-hits"  # this run's hits only: the paired test takes every file in the folder
$PY -m model.evaluate --dataset "${datasets[@]}" --checkpoints "$@" --hits "$OUT/heldout-hits" \
  --out "$OUT/heldout.json" --threads "${THREADS:-1}"
$PY -m evaluation.paired --reference "$REFERENCE" --hits-dir "$OUT/heldout-hits" | tee "$OUT/heldout-paired.md"
