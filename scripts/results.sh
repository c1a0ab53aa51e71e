#!/usr/bin/env bash
# Regenerates the figures of docs/RESULTS.md through the HTTP API, exactly as an outside evaluation would:
# renders the held-out towns, serves each shipped checkpoint on loopback, runs `prfusion eval` on each town,
# and writes one comparison table per town.
#   usage: scripts/results.sh [OUT_DIR=var/results]
#   env: VARIANTS ("image-gem points late-fusion prfusion prfusion++"), CHECKPOINTS (model/checkpoints),
#        TOWNS ("3001 3002"), TAG (prefix of report names), PORT, KEEP_REPORTS=1 (skip a variant whose
#        reports already exist for every town, e.g. to finish an interrupted run), REFERENCE (prfusion++: the
#        model the others are compared with query by query over all towns, evaluation/paired.py)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-var/results}
VARIANTS=${VARIANTS:-"image-gem points late-fusion prfusion prfusion++"}
TOWNS=${TOWNS:-"3001 3002"}
CHECKPOINTS=${CHECKPOINTS:-model/checkpoints}
TAG=${TAG:-}
PORT=${PORT:-8765}
PY=${PY:-.venv/bin/python}
TOKEN=results-operator-token
mkdir -p "$OUT"
for seed in $TOWNS; do
  [ -f "$OUT/town-$seed/manifest.json" ] || $PY prfusion_cli.py synth --seed "$seed" --out "$OUT/town-$seed" --frames 120 --quiet
done
for variant in $VARIANTS; do
  if [ "${KEEP_REPORTS:-0}" = 1 ]; then
    done_all=1
    for seed in $TOWNS; do [ -f "$OUT/report-$TAG$variant-$seed/report.json" ] || done_all=0; done
    [ "$done_all" = 1 ] && continue
  fi
  rm -rf "$OUT/var-$TAG$variant"
  PRFUSION_API_KEYS="operator:$TOKEN" $PY prfusion_cli.py serve --port "$PORT" --data-dir "$OUT/var-$TAG$variant" \
    --checkpoint "$CHECKPOINTS/$variant.pt" > "$OUT/serve-$TAG$variant.log" 2>&1 &
  server=$!
  trap 'kill $server 2>/dev/null || true' EXIT
  for seed in $TOWNS; do
    $PY prfusion_cli.py eval --server "http://127.0.0.1:$PORT" --dataset "$OUT/town-$seed" --token "$TOKEN" \
      --out "$OUT/report-$TAG$variant-$seed" --no-progress
  done
  kill $server; wait $server 2>/dev/null || true
done
for seed in $TOWNS; do
  args=()
  for variant in $VARIANTS; do args+=("$variant=$OUT/report-$TAG$variant-$seed/report.json"); done
  $PY -m evaluation.report "${args[@]}" --out "$OUT/${TAG}comparison-$seed" --title "SynthTown town $seed (held out)"
done
REFERENCE=${REFERENCE:-prfusion++}
if [[ " $VARIANTS " == *" $REFERENCE "* ]]; then
  args=()
  for variant in $VARIANTS; do
    paths=()
    for seed in $TOWNS; do paths+=("$OUT/report-$TAG$variant-$seed/report.json"); done
    args+=("$variant=$(IFS=,; echo "${paths[*]}")")
  done
  $PY -m evaluation.paired --reference "$REFERENCE" "${args[@]}" > "$OUT/${TAG}paired.md"
  cat "$OUT/${TAG}paired.md"
fi
echo "results: $OUT/${TAG}comparison-*/comparison.md"
