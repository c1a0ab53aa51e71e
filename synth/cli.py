"""`prfusion synth`: render a SynthTown benchmark (database run + one query run per condition) to disk."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sensordata.frame import CONDITIONS
from synth.generate import DEFAULT_FRAMES, generate


def _conditions(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(c.strip() for c in text.split(",") if c.strip()))  # drop repeats
    unknown = [c for c in names if c not in CONDITIONS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown condition(s) {unknown}; choose from {','.join(CONDITIONS)}"
        )
    return names


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--seed", type=int, required=True, help="town seed (evaluation and training towns differ)"
    )
    parser.add_argument("--out", required=True, help="output directory (the SynthTown layout)")
    parser.add_argument(
        "--frames",
        type=_positive,
        default=DEFAULT_FRAMES,
        help=f"frames of the database run, 2.5 m apart; each query run has as many "
        f"(default {DEFAULT_FRAMES})",
    )
    parser.add_argument(
        "--conditions",
        type=_conditions,
        default=CONDITIONS,
        help=f"query conditions, comma-separated (default: all of {','.join(CONDITIONS)})",
    )
    parser.add_argument(
        "--workers", type=_positive, default=2, help="render processes (default 2; 1 renders in-process)"
    )
    parser.add_argument(
        "--hard",
        action="store_true",
        help="the hard tier: repeated block geometry and repeated façades, so only the two sensors "
        "together tell places apart (docs/SYNTHTOWN.md)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"prfusion synth: --out {out} exists and is not a directory", file=sys.stderr)
        return 2
    summary = generate(
        args.seed,
        args.out,
        args.frames,
        args.conditions,
        args.workers,
        progress=not args.quiet,
        hard=args.hard,
    )
    print(
        f"synthtown {'hard ' if args.hard else ''}seed {args.seed}: {summary['frames']} frames in "
        f"{summary['runs']} runs -> {args.out} "
        f"in {summary['seconds']:.1f} s ({summary['frames_per_s']:.1f} frames/s)"
    )
    return 0
