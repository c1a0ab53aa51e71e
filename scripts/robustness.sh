#!/usr/bin/env bash
# The paper's robustness sweeps through the HTTP API (docs/RESULTS.md): image Gaussian noise for every
# variant given, and the extrinsic-error sweep (applied by the harness to PRFusion++ only), on one held-out town.
#   usage: scripts/robustness.sh [OUT_DIR=var/results] ; env VARIANTS, TOWN (3001), STRIDE (4), PORT
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-var/results}
VARIANTS=${VARIANTS:-"image-gem late-fusion prfusion prfusion++"}
TOWN=${TOWN:-3001}
STRIDE=${STRIDE:-4}
PORT=${PORT:-8766}
PY=${PY:-.venv/bin/python}
TOKEN=results-operator-token
mkdir -p "$OUT"
[ -f "$OUT/town-$TOWN/manifest.json" ] || $PY prfusion_cli.py synth --seed "$TOWN" --out "$OUT/town-$TOWN" --frames 120 --quiet
args=()
for variant in $VARIANTS; do
  rm -rf "$OUT/var-robust-$variant"
  PRFUSION_API_KEYS="operator:$TOKEN" $PY prfusion_cli.py serve --port "$PORT" --data-dir "$OUT/var-robust-$variant" \
    --checkpoint "model/checkpoints/$variant.pt" > "$OUT/serve-robust-$variant.log" 2>&1 &
  server=$!
  trap 'kill $server 2>/dev/null || true' EXIT
  $PY prfusion_cli.py eval --server "http://127.0.0.1:$PORT" --dataset "$OUT/town-$TOWN" --token "$TOKEN" \
    --out "$OUT/robust-$variant-$TOWN" --robustness --robustness-stride "$STRIDE" --no-progress
  kill $server; wait $server 2>/dev/null || true
  args+=("$variant=$OUT/robust-$variant-$TOWN/report.json")
done
$PY -m evaluation.report "${args[@]}" --out "$OUT/robustness-$TOWN" --title "Robustness, town $TOWN (held out)"
echo "robustness: $OUT/robustness-$TOWN"
