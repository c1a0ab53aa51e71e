#!/usr/bin/env bash
# AR@1 of two replicas over one Milvus (enrol + query through A, then query only through B: B finds every
# place A enrolled and enrols none) against the embedded store, on one held-out SynthTown town, through
# `prfusion eval` (docs/RELIABILITY.md, "Replicas over Milvus").
#   usage: scripts/replicas_ar1.sh TOWN_DIR OUT_DIR   (e.g. var/town-3001 var/replicas-ar1)
set -euo pipefail
cd "$(dirname "$0")/.."
TOWN=$1
OUT=$2
PY=${PY:-.venv/bin/python}
TOKEN=ar1-admin-token-0123456789
export PYTHONPATH=$PWD PRFUSION_API_KEYS="admin:$TOKEN" PRFUSION_LOG_LEVEL=warning PRFUSION_WORKERS=1
mkdir -p "$OUT"
pids=()
cleanup() { for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
port() { $PY -c 'from index.milvus_local import free_port; print(free_port())'; }
MILVUS_PORT=$(port)
$PY -m index.milvus_local --data "$OUT/milvus" --port "$MILVUS_PORT" --time-tick-ms 20 > "$OUT/milvus.log" 2>&1 &
pids+=($!)
E=$(port); A=$(port); B=$(port)
$PY prfusion_cli.py serve --port "$E" --data-dir "$OUT/embedded" > "$OUT/embedded.log" 2>&1 &
pids+=($!)
until grep -q "milvus ready" "$OUT/milvus.log"; do sleep 1; done
for p in "$A" "$B"; do
  PRFUSION_STORE=milvus PRFUSION_MILVUS_URI="http://127.0.0.1:$MILVUS_PORT" \
    $PY prfusion_cli.py serve --port "$p" --data-dir "$OUT/unused-$p" > "$OUT/replica-$p.log" 2>&1 &
  pids+=($!)
done
run_eval() { $PY prfusion_cli.py eval --server "http://127.0.0.1:$1" --dataset "$TOWN" --token "$TOKEN" \
  --out "$OUT/$2" --no-progress --timeout 900; }
run_eval "$E" embedded
run_eval "$A" replica-a
run_eval "$B" replica-b
$PY - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
for name in ("embedded", "replica-a", "replica-b"):
    report = json.loads((out / name / "report.json").read_text())
    row = {"eval": name, "AR@1": report["AR@1"], "queries": len(report["queries"]),
           "enrolled_now": report["enrollment"]["enrolled_now"], "index": report["server"]["index"]}
    print(json.dumps(row))
PY
