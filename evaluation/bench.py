"""`prfusion bench model|index|http|report`: dispatches to the benchmark living beside what it measures.

``--record`` (any bench) runs it with ``--json`` and appends what it prints, stamped with the command
and the time, to ``docs/bench/<target>.jsonl``; ``prfusion bench report`` then regenerates the
measured blocks of docs/BENCHMARKS.md from those records (evaluation/bench_report.py).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import logging
import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path

log = logging.getLogger("prfusion.evaluation")

TARGETS = {
    "model": "evaluation.model_bench",
    "index": "index.bench",
    "http": "tools.http_bench",
    "report": "evaluation.bench_report",
}
RECORD_DIR = Path(__file__).resolve().parent.parent / "docs" / "bench"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target", choices=sorted(TARGETS), help="what to benchmark (report: rewrite BENCHMARKS.md)"
    )
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark, and --record")


def json_values(text: str) -> list[dict]:
    """Every JSON object printed to stdout, one per line or pretty-printed, in order."""
    decoder, values, pos = json.JSONDecoder(), [], 0
    while (start := text.find("{", pos)) >= 0:
        value, pos = decoder.raw_decode(text, start)
        values.append(value)
    return values


def main(args: argparse.Namespace) -> int:
    module = importlib.import_module(TARGETS[args.target])
    parser = argparse.ArgumentParser(prog=f"prfusion bench {args.target}")
    module.add_arguments(parser)
    rest = list(args.rest)
    record = "--record" in rest and args.target != "report"
    if not record:
        return int(module.main(parser.parse_args(rest)) or 0)
    rest = [a for a in rest if a != "--record"]
    command = shlex.join(["prfusion", "bench", args.target, *rest, "--record"])
    if "--json" not in rest:
        rest.append("--json")
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        code = int(module.main(parser.parse_args(rest)) or 0)
    sys.stdout.write(captured.getvalue())
    stamp = {"command": command, "recorded_at": datetime.now(UTC).isoformat(timespec="seconds")}
    values = [{**value, **stamp, "run": stamp["recorded_at"]} for value in json_values(captured.getvalue())]
    RECORD_DIR.mkdir(parents=True, exist_ok=True)
    path = RECORD_DIR / f"{args.target}.jsonl"
    with path.open("a") as fh:
        fh.writelines(json.dumps(value) + "\n" for value in values)
    log.info("recorded %d JSON object(s) to %s", len(values), path)
    return code
