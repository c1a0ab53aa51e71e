"""`prfusion degrade --dataset IN --out OUT --spec SPEC --seed S`: write a copy of a dataset whose query
runs' sensors are degraded (sensordata/degrade.py), in the SynthTown layout every tool reads.

The database runs are copied unchanged: the benchmark's map is made with the full rig. The same input,
spec and seed give byte-identical files.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sensordata.degrade import KEYS, DegradeSpecError, degrade_dataset, parse_spec
from sensordata.registry import open_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--dataset", required=True, type=Path, help="input dataset (any layout the readers open)"
    )
    parser.add_argument("--out", required=True, type=Path, help="output directory (SynthTown layout)")
    parser.add_argument(
        "--spec",
        required=True,
        help="comma-separated degradations: " + ", ".join(f"{k} ({v.help})" for k, v in KEYS.items()),
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")


def main(args: argparse.Namespace) -> int:
    from synth.generate import write_dataset  # the SynthTown layout writer (moves with the readers)

    try:
        spec = parse_spec(args.spec)
        dataset = open_dataset(args.dataset)
    except (DegradeSpecError, FileNotFoundError, ValueError) as err:
        print(f"prfusion degrade: {err}", file=sys.stderr)
        return 2
    if args.out.resolve() == Path(args.dataset).resolve():
        print("prfusion degrade: --out must differ from --dataset", file=sys.stderr)
        return 2
    started = time.perf_counter()
    degraded = degrade_dataset(dataset, spec, args.seed)
    write_dataset(args.out, degraded)
    frames = sum(len(r) for r in degraded.query_runs)
    print(
        f"degrade {spec.text or 'clean'} (seed {args.seed}): {frames} query frames of {dataset.name} -> "
        f"{args.out} in {time.perf_counter() - started:.1f} s"
    )
    return 0
