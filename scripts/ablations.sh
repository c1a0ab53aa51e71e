#!/usr/bin/env bash
# The ablation table of docs/RESULTS.md: trains each paper ablation of prfusion++ with the shipped five's budget and
# recipe (10 epochs x 60 steps, today's training defaults) on the SynthTown training towns, then scores every one
# through the HTTP API on the held-out towns with scripts/results.sh. The full model's row is prfusion++-paper
# (the default ModelConfig, the paper's network each ablation changes one thing of; shipped as prfusion++ until session 8,
# when prfusion++ got gated, zero-initialised fusion branches). At the shipped budget the no-LFM row is the shipped
# prfusion.pt (the same network: training here is deterministic and the variant name enters only labels,
# docs/experiments/2026-12-14-shipped-checkpoints-training.md), copied in unless CKPT_DIR has it.
# A training whose sidecar has fewer than EPOCHS epochs (an interrupted run) is resumed, a finished one skipped.
#   usage: scripts/ablations.sh [OUT_DIR=var/results] ; env CKPT_DIR (var/ablations10), EPOCHS (10), STEPS (60),
#          JOBS (2 trainings side by side, one torch thread each), RECIPE (extra `prfusion train` flags),
#          ABLATIONS (which ablations to train and score), KEEP_REPORTS=1 (see scripts/results.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-var/results}
CKPT_DIR=${CKPT_DIR:-var/ablations10}
EPOCHS=${EPOCHS:-10}
STEPS=${STEPS:-60}
JOBS=${JOBS:-2}
RECIPE=${RECIPE:-}
PY=${PY:-.venv/bin/python}
ABLATIONS=${ABLATIONS:-"prfusion++-no-gfm prfusion++-no-ndm prfusion++-vanilla-attn prfusion++-metric-no-ode prfusion++-no-activation prfusion++-gfm-add prfusion++-no-lfm"}
mkdir -p "$CKPT_DIR" var/log
# the shipped five's budget, as their sidecar records it
SHIPPED_BUDGET=$($PY -c 'import json; s = json.load(open("model/checkpoints/prfusion++.json"))["settings"]
print(s["epochs"], s["steps_per_epoch"], sep="/")')
if [ "$EPOCHS/$STEPS" = "$SHIPPED_BUDGET" ] && [ -z "$RECIPE" ]; then
  for pair in prfusion++-no-lfm:prfusion; do
    row=${pair%%:*} shipped=${pair#*:}
    [ -f "$CKPT_DIR/$row.pt" ] && continue
    cp "model/checkpoints/$shipped.pt" "$CKPT_DIR/$row.pt"
    cp "model/checkpoints/$shipped.json" "$CKPT_DIR/$row.json"
  done
fi
train_one() {
  local variant=$1 done_epochs resume=()
  # the checkpoint is rewritten after every epoch, so a file on disk may be an interrupted run
  done_epochs=$($PY -c 'import json, sys; print(json.load(open(sys.argv[1])).get("epochs_done", 0))' \
    "$CKPT_DIR/$variant.json" 2>/dev/null || echo 0)
  [ "$done_epochs" -ge "$EPOCHS" ] && return 0
  [ "$done_epochs" -gt 0 ] && resume=(--resume)
  # shellcheck disable=SC2086  # RECIPE is a list of flags
  $PY prfusion_cli.py train --config "$variant" --out "$CKPT_DIR/$variant.pt" --epochs "$EPOCHS" \
    --steps-per-epoch "$STEPS" --threads 1 "${resume[@]}" $RECIPE >> "var/log/ablate-$variant.log" 2>&1
  echo "$variant: $(tail -n 1 "var/log/ablate-$variant.log")"
}
export -f train_one
export CKPT_DIR EPOCHS STEPS RECIPE PY
VARIANTS="prfusion++-paper $ABLATIONS"
printf '%s\n' $VARIANTS | xargs -P "$JOBS" -I{} bash -c 'train_one "$1"' _ {}
VARIANTS="$VARIANTS" CHECKPOINTS="$CKPT_DIR" TAG=ablation10- REFERENCE=prfusion++-paper scripts/results.sh "$OUT"
