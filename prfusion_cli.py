"""The one `prfusion` console script; each subcommand lives beside what it runs."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module exposing `add_arguments(parser)` and `main(args) -> int`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("synth.cli", "render a SynthTown benchmark to disk"),
    "train": ("model.train", "train a descriptor model from a config"),
    "serve": ("service.cli", "run the HTTP place-recognition service"),
    "eval": ("evaluation.cli", "evaluate a running service on a dataset over HTTP"),
    "bench": ("evaluation.bench", "benchmarks: model | index | http; report rewrites docs/BENCHMARKS.md"),
    "soak": ("service.soak", "long load + crash run against a real server; prints figures, writes JSON"),
    "fuzz": ("service.fuzz", "generated inputs over every route and upload format against a real server"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prfusion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text)
        sub_parser.set_defaults(_module=module_name)
        module = importlib.import_module(module_name)
        module.add_arguments(sub_parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Build only the chosen subcommand's parser so `prfusion synth` does not import torch/FastAPI.
    if argv and argv[0] in SUBCOMMANDS:
        module_name, help_text = SUBCOMMANDS[argv[0]]
        parser = argparse.ArgumentParser(prog=f"prfusion {argv[0]}", description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(parser)
        return int(module.main(parser.parse_args(argv[1:])) or 0)
    build_parser().parse_args(argv)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
