#!/usr/bin/env bash
# The ablation table of docs/RESULTS.md: trains the full prfusion++ and each paper ablation with the same small
# budget (1 epoch x 60 steps, 960 training frames each) on the SynthTown training towns, then scores every one
# through the HTTP API on the held-out towns with scripts/results.sh.
#   usage: scripts/ablations.sh [OUT_DIR=var/results] ; env CKPT_DIR (var/ablations), EPOCHS (1), STEPS (60),
#          KEEP_REPORTS=1 (see scripts/results.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-var/results}
CKPT_DIR=${CKPT_DIR:-var/ablations}
EPOCHS=${EPOCHS:-1}
STEPS=${STEPS:-60}
PY=${PY:-.venv/bin/python}
# The table in docs/RESULTS.md was trained before the daylight curriculum and the per-modality losses became the
# defaults (session 5); RECIPE="" trains the ablations with today's defaults instead (3 daylight epochs would be
# all of a 1-epoch run).
RECIPE=${RECIPE-"--daylight-epochs 0 --block-loss-weight 0"}
VARIANTS="prfusion++ prfusion++-no-gfm prfusion++-no-ndm prfusion++-no-lfm prfusion++-vanilla-attn prfusion++-metric-no-ode prfusion++-no-activation prfusion++-gfm-add"
mkdir -p "$CKPT_DIR" var/log
for variant in $VARIANTS; do
  [ -f "$CKPT_DIR/$variant.pt" ] && continue
  $PY prfusion_cli.py train --config "$variant" --out "$CKPT_DIR/$variant.pt" --epochs "$EPOCHS" \
    --steps-per-epoch "$STEPS" $RECIPE > "var/log/ablate-$variant.log" 2>&1
  tail -n 1 "var/log/ablate-$variant.log"
done
VARIANTS="$VARIANTS" CHECKPOINTS="$CKPT_DIR" TAG=ablation- scripts/results.sh "$OUT"
