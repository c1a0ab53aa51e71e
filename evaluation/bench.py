"""`prfusion bench model|index|http`: dispatches to the benchmark living beside what it measures."""

from __future__ import annotations

import argparse
import importlib

TARGETS = {
    "model": "model.bench",
    "index": "index.bench",
    "http": "service.bench",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", choices=sorted(TARGETS), help="what to benchmark")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark")


def main(args: argparse.Namespace) -> int:
    module = importlib.import_module(TARGETS[args.target])
    parser = argparse.ArgumentParser(prog=f"prfusion bench {args.target}")
    module.add_arguments(parser)
    return int(module.main(parser.parse_args(args.rest)) or 0)
